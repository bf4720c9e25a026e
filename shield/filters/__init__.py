"""The shields on the executed control: the protocol and its result (:mod:`~shield.filters.base`),
the backup-verified shield (:mod:`~shield.filters.backup`, the default) and the paper's CBVF-QP
(:mod:`~shield.filters.cbvf`, with its QP in :mod:`~shield.filters.qp` and
:mod:`~shield.filters.small_qp`)."""
