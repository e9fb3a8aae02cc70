import pytest
import torch

from focus_rs.utils.threads import pinned_torch_threads


def test_pins_inside_the_block_and_restores_after_an_exception():
    before = torch.get_num_threads()
    target = before + 1
    with pytest.raises(RuntimeError, match="boom"):
        with pinned_torch_threads(target):
            assert torch.get_num_threads() == target
            raise RuntimeError("boom")
    assert torch.get_num_threads() == before
