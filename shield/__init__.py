"""shield package."""
