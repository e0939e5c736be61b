"""The reward network's input adapter: channel selection and per-frame standardisation, saved with the weights."""

from __future__ import annotations

import json

import pytest
import torch

from creste_lab.reward.config import DistillConfig, MsfcnConfig, y_bev_channels
from creste_lab.reward.msfcn import InputAdapter, MultiScaleFCN
from creste_lab.reward.train import load_checkpoint, save_checkpoint

TINY = MsfcnConfig(prepool=(8, 8), skip=(8, 4), trunk=(8, 8), norm="none")


def test_selection_equals_a_network_on_the_selected_channels():
    torch.manual_seed(0)
    x = torch.randn(2, 6, 8, 16)
    sel = MultiScaleFCN(6, TINY, channels=(4, 1, 2)).eval()
    plain = MultiScaleFCN(3, TINY).eval()
    plain.load_state_dict({k: v for k, v in sel.state_dict().items() if not k.startswith("adapter.")})
    torch.testing.assert_close(sel(x), plain(x[:, [4, 1, 2]]))


def test_frame_norm_hand_values():
    mask = torch.tensor([[True, True], [True, False]])
    a = InputAdapter(1, frame_norm_mask=mask)
    x = torch.tensor([[[[1.0, 3.0], [5.0, 100.0]]]])
    out = a(x)[0, 0]
    torch.testing.assert_close(out[mask], torch.tensor([-1.0, 0.0, 1.0]))  # mean 3, standard deviation 2 over the mask
    assert float(out[1, 1]) == pytest.approx(48.5)  # outside: the same shift and scale
    flat = a(torch.full((1, 1, 2, 2), 7.0))  # constant over the mask: 0 everywhere, no division by zero
    assert torch.isfinite(flat).all() and float(flat.abs().max()) == 0.0


def test_checkpoint_round_trip_keeps_the_adapter(tmp_path):
    torch.manual_seed(0)
    mask = torch.zeros(8, 16, dtype=torch.bool)
    mask[2:, 3:12] = True
    net = MultiScaleFCN(5, TINY, channels=(0, 3, 4), frame_norm_mask=mask).eval()
    x = torch.randn(3, 5, 8, 16)
    save_checkpoint(net, tmp_path / "a")
    meta = json.loads((tmp_path / "a" / "reward.json").read_text())
    assert meta["input"] == {"channels": [0, 3, 4], "frame_norm_shape": [8, 16]} and meta["in_channels"] == 5
    loaded = load_checkpoint(tmp_path / "a")
    assert torch.equal(loaded.adapter.mask, mask)  # the mask's values come back with the weights
    torch.testing.assert_close(loaded(x), net(x))
    save_checkpoint(MultiScaleFCN(5, TINY), tmp_path / "b")  # no adapter: recorded as none, loads as none
    assert json.loads((tmp_path / "b" / "reward.json").read_text())["input"] is None
    assert load_checkpoint(tmp_path / "b").adapter is None


def test_y_bev_channel_groups_and_errors():
    names = ["static"] * 3 + ["dynamic"] * 2 + ["elevation_min_m", "elevation_height_m"] + ["semantic"] * 2
    assert y_bev_channels(names, ("semantic", "elevation")) == (5, 6, 7, 8)
    assert y_bev_channels(names, ("static",)) == (0, 1, 2)
    with pytest.raises(ValueError, match=r"no \['semantic'\] channels"):
        y_bev_channels(names[:7], ("semantic",))
    with pytest.raises(ValueError, match="subset of"):
        DistillConfig(input_groups=("colour",))
    with pytest.raises(ValueError, match="distinct indices"):
        InputAdapter(3, channels=(0, 3))
    with pytest.raises(ValueError, match="non-empty"):
        InputAdapter(3, frame_norm_mask=torch.zeros(2, 2, dtype=torch.bool))
