"""The registry of random streams: distinct by construction, and the training streams unchanged."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from deep.seeding import STREAMS, stream_seed


def sequence_seed(*keys: int) -> int:
    """numpy's SeedSequence seed of ``keys``, computed here without deep.seeding."""
    return int(np.random.SeedSequence(list(keys)).generate_state(1)[0])


def seeds_of_a_run_an_evaluation_and_a_video(seed: int, eval_seed: int, video_seed: int) -> dict[tuple, int]:
    """Every seed that training (incl. the adversary), an evaluation on the 21-env grid (10 episodes)
    and a 3-tile, 2-episode video draw, keyed by what draws it."""
    seeds = {("train_reset", e): stream_seed("train_reset", seed, e) for e in range(200)}
    for name in ("train_actor", "adversary", "adversary_actor", "adversary_mixing"):
        seeds[(name,)] = stream_seed(name, seed)
    seeds[("eval_actor",)] = stream_seed("eval_actor", seed)
    seeds |= {("eval_reset", i, k): stream_seed("eval_reset", eval_seed, i, k)
              for i, k in itertools.product(range(21), range(10))}  # fmt: skip
    seeds |= {("video_actor", i): stream_seed("video_actor", video_seed, i) for i in range(3)}
    seeds |= {("video_reset", i, k): stream_seed("video_reset", video_seed, i, k)
              for i, k in itertools.product(range(3), range(2))}  # fmt: skip
    return seeds


@pytest.mark.parametrize("seed, eval_seed, video_seed", [(0, 0, 0), (1, 0, 0), (3, 3, 3), (0, 1, 2)])
def test_all_streams_of_a_run_its_evaluation_and_its_video_are_distinct(seed, eval_seed, video_seed):
    seeds = seeds_of_a_run_an_evaluation_and_a_video(seed, eval_seed, video_seed)
    values = list(seeds.values())
    assert len(set(values)) == len(values)


def test_stream_numbers_are_distinct():
    numbers = [number for number, _ in STREAMS.values()]
    assert len(set(numbers)) == len(numbers)


def test_the_collisions_of_variable_length_keys_are_gone():
    # With the old variable-length keys, evaluation's noise seed (s, 1) equalled its first reset (s, 1, 0, 0).
    assert sequence_seed(0, 1) == sequence_seed(0, 1, 0, 0)
    assert stream_seed("eval_actor", 0) != stream_seed("eval_reset", 0, 0, 0)
    # ... and video tile 0's noise (s, 2, 0) equalled the training actor's (s, 2).
    assert stream_seed("video_actor", 0, 0) != stream_seed("train_actor", 0)


@pytest.mark.parametrize("seed", [0, 1, 7])
def test_training_and_evaluation_reset_streams_keep_the_committed_runs_seeds(seed):
    # The keys the committed runs were trained and evaluated with: (s, 0, episode), (s, 2), (s, 3..5), (s, 1, i, k).
    assert [stream_seed("train_reset", seed, e) for e in range(5)] == [sequence_seed(seed, 0, e) for e in range(5)]
    assert stream_seed("train_actor", seed) == sequence_seed(seed, 2)
    assert [stream_seed(n, seed) for n in ("adversary", "adversary_actor", "adversary_mixing")] == [
        sequence_seed(seed, 3), sequence_seed(seed, 4), sequence_seed(seed, 5)]
    assert stream_seed("eval_reset", seed, 4, 9) == sequence_seed(seed, 1, 4, 9)


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: stream_seed("nope", 0), "unknown random stream 'nope'"),
        (lambda: stream_seed("train_reset", 0), "takes 1 indices (episode), got 0"),
        (lambda: stream_seed("train_actor", 0, 3), "takes 0 indices (none), got 1"),
        (lambda: stream_seed("eval_reset", -1, 0, 0), "non-negative integers"),
        (lambda: stream_seed("video_actor", 0, 1.5), "non-negative integers"),
    ],
)
def test_bad_stream_requests_name_what_is_wrong(call, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        call()
