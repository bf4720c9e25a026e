"""Experiments on top of the world, the shield and the planners: runs, benchmarks, the CLI."""
