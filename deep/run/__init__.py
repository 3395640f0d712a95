"""One run's life: training (``train``), checkpoints and the run directory's lock and contract
(``checkpoint``, ``rundir``), process settings and the machine's description (``process``,
``hardware``), TensorBoard events (``board``), evaluation, video and the CRPO diagnosis of a run
(``evaluate``, ``video``, ``diagnose``). May import: ``agent``, ``figures`` and deep's root; nothing
of ``studies``.
"""
