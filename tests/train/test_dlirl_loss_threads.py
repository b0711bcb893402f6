"""Training the archetype on two torch threads (the two axis networks side by side)."""

from __future__ import annotations

import numpy as np
import torch

from dlirl.features.samples import Samples
from dlirl.models.dlirl import DlirlConfig, DlirlModel
from dlirl.torchdevice import single_thread
from dlirl.train.dlirl import train_archetype


def _train(train: Samples, val: Samples, threads: int) -> DlirlModel:
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        m = train_archetype(train, val, cumulants="learned", epochs=2, seed=3, progress=False,
                            config=DlirlConfig(encoder="small"))
        assert torch.get_num_threads() == threads  # the count given back after training
        return m
    finally:
        torch.set_num_threads(before)


def test_two_threads_train_the_one_thread_model_bit_for_bit(
        source_split: tuple[Samples, Samples]) -> None:
    """Same seed, same model on 1 and 2 threads: every parameter and every history figure
    (losses per axis, validation loss) equal, not only close."""
    train, val = source_split
    train, val = train.select(np.arange(400)), val.select(np.arange(100))
    with single_thread():
        one = _train(train, val, 1)
    two = _train(train, val, 2)
    assert one.meta["history"] == two.meta["history"]
    assert len(one.meta["history"]) == 2 and one.meta["history"][0]["lat_itd"] > 0
    for k, v in one.state_dict().items():
        assert torch.equal(v, two.state_dict()[k]), k
