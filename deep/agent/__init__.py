"""The agent: the learner's math and its shell, acting, and the adversary baseline's learner.

Holds the pure update (``targets``, ``mpo``, ``crpo``, ``update``), the networks, the replay buffer,
the running normaliser, ``learner`` (K stacked seeds' parameters, optimizer, generators), ``actor``
(the host-side policy and the lockstep ``Collector``), ``adversary`` and ``devices`` (the device paths
and the fake accelerator). May import: deep's root (``config``, ``seeding``, ``io``, ``envs``) and
``ramu_ref``; nothing of ``run``, ``figures`` or ``studies``.
"""
