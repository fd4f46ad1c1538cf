import dataclasses

import pytest

from policy.config import PAPER, TINY, UFONetConfig, get_config
from policy.ufonet import UFONet


def params(cfg: UFONetConfig) -> int:
    return sum(p.numel() for p in UFONet(cfg).parameters())


def test_presets_are_named_and_tiny_is_small():
    assert get_config("paper") == PAPER and get_config("tiny") == TINY
    assert params(TINY) < 1_000_000
    assert params(PAPER) > 5_000_000
    with pytest.raises(ValueError, match="known: \\['paper', 'tiny'\\]"):
        get_config("huge")


def test_paper_preset_carries_the_released_numbers():
    assert PAPER.encoder_channels == (64, 64, 128, 256) and PAPER.first_kernel == 5
    assert (PAPER.feature_dim, PAPER.attention_layers, PAPER.dense_channels) == (64, 2, (128, 128))
    assert PAPER.global_channels == (256, 1024) and PAPER.num_candidates == 8
    assert (PAPER.num_points, PAPER.num_presample, PAPER.voxel_size) == (4000, 20000, 0.002)
    # R_CA = 0.7 R_C + 0.3 R_A, as the authors' released code: the alignment head weighs 0.3
    assert (PAPER.nocs_alpha, PAPER.alignment_weight, PAPER.smoothed_threshold) == (50.0, 0.3, 0.1)


@pytest.mark.parametrize("change, message", [
    ({"num_points": 100}, "min_points <= num_points"),
    ({"alignment_weight": 1.5}, "alignment_weight=1.5"),
    ({"backbone_voxel_size": 0.0}, "backbone_voxel_size=0.0"),
    ({"first_kernel": 4}, "first_kernel=4"),
    ({"attention_heads": 3}, "attention_heads=3"),
    ({"num_candidates": 1}, "num_candidates=1"),
    ({"encoder_channels": (1, 2)}, "encoder_channels=\\(1, 2\\)"),
])
def test_bad_values_are_named(change, message):
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(TINY, **change)


def test_dict_round_trip_and_differences():
    assert UFONetConfig.from_dict(TINY.to_dict()) == TINY
    assert set(TINY.differences(dataclasses.replace(TINY, alignment_weight=0.5))) == {"alignment_weight"}
    with pytest.raises(ValueError, match="unknown UFONetConfig fields: \\['colour'\\]"):
        UFONetConfig.from_dict({"colour": 1})
