"""Figures: the evaluation plot and the shared drawing code (``plots``), learning curves and
``ramu plot`` (``curves``). Read logs and configs only. May import: deep's root (``config``, ``io``,
``envs``); nothing of ``agent``, ``run`` or ``studies``. No torch.
"""
