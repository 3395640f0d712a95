"""Studies: the shipped study descriptions (``*.toml``, loaded by name with
:func:`deep.studies.study.load_study`), their parsing and expansion (``study``), running them in
parallel and resumably (``sweep``), and the report over their runs (``report``). May import: ``run``,
``figures`` and deep's root; the reading commands (``ramu report``, ``ramu sweep --list``) never import
torch, so ``run``'s torch modules are imported only where a run is trained or read.
"""
