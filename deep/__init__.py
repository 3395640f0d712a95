"""The deep learner, in four sub-packages whose imports point one way (tests/test_structure.py):

    root (config, seeding, io, envs/)  <  agent/, figures/  <  run/  <  studies/  <  cli

``agent``: the learner's math, its shell and acting; ``figures``: plots and learning curves;
``run``: one run's training, checkpoints, evaluation, video and diagnosis; ``studies``: study files,
sweeps and reports. The root holds what all of them use: ``config`` (every setting's one home),
``seeding`` (the registry of random streams), ``io`` (atomic files, CSV logs) and ``envs`` (the safe
tasks); ``cli`` and ``__main__`` are the entry, above everything.
"""
