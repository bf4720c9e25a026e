"""The HJ value functions: the games (:mod:`~shield.values.games`), their lattices
(:mod:`~shield.values.grids`), solvers (:mod:`~shield.values.precompute`,
:mod:`~shield.values.discrete`), the on-disk cache (:mod:`~shield.values.cache`) and the
batched interpolants that read them (:mod:`~shield.values.value_function`,
:mod:`~shield.values.native`, :mod:`~shield.values.post_field`)."""
