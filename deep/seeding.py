"""The one registry of random streams: every seed a run, an evaluation or a video uses comes from here.

A stream is named; its seed is derived from (seed, stream number, index, index) through numpy's
``SeedSequence``, always with ``KEY_LENGTH`` keys. SeedSequence pads short keys with zeros, so
variable-length keys could coincide (``(s, 1)`` equals ``(s, 1, 0, 0)``: evaluation's action-noise
seed once equalled the reset seed of its first episode); with fixed-length keys, two seeds are equal
only if stream and indices are, and every stream has its own number. The numbers of the training
streams are those the committed runs were trained with (the zero padding makes today's fixed-length
keys equal to the older, shorter ones), so those runs stay reproducible.

The learner's own torch generators and initialisation use the run seed itself (``Learner``), not a
stream: that too is how every committed run was trained.
"""

from __future__ import annotations

import numpy as np

KEY_LENGTH = 4  # (seed, stream, index, index)
# name -> (stream number, indices it takes). Never renumber a stream: seeds of recorded runs depend on it.
STREAMS = {
    "train_reset": (0, ("episode",)),  # reset seed of training episode e
    "eval_reset": (1, ("env", "episode")),  # reset seed of evaluation episode k in test env i
    "train_actor": (2, ()),  # the training actor's action noise
    "adversary": (3, ()),  # adv: the adversary's networks and batches
    "adversary_actor": (4, ()),  # adv: the adversary's action noise
    "adversary_mixing": (5, ()),  # adv: whose action is executed
    "eval_actor": (6, ()),  # the evaluated policy's action noise
    "video_reset": (7, ("tile", "episode")),  # reset seed of video episode k in tile i
    "video_actor": (8, ("tile",)),  # the action noise of video tile i
    "crpo_estimate": (9, ()),  # ramu crpo-estimate: the noise of the target-policy actions
}


def stream_seed(name: str, seed: int, *index: int) -> int:
    """The 32-bit seed of stream ``name`` for ``seed`` (a run's or an evaluation's) at ``index``.

    ``index`` must give exactly the stream's indices (e.g. ``stream_seed("train_reset", 3, 17)``: the
    reset seed of run 3's episode 17); all keys must be non-negative integers.
    """
    if name not in STREAMS:
        raise ValueError(f"unknown random stream {name!r}; choose from {', '.join(STREAMS)}")
    number, names = STREAMS[name]
    if len(index) != len(names):
        raise ValueError(f"stream {name!r} takes {len(names)} indices ({', '.join(names) or 'none'}), got {len(index)}")
    keys = (seed, number, *index)
    if any(not isinstance(k, (int, np.integer)) or k < 0 for k in keys):
        raise ValueError(f"stream {name!r}: seed and indices must be non-negative integers, got {keys}")
    padded = [int(k) for k in keys] + [0] * (KEY_LENGTH - len(keys))
    return int(np.random.SeedSequence(padded).generate_state(1)[0])
