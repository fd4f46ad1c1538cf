"""UFONet configuration: one dataclass, two named presets (``paper`` and ``tiny``) on one code path."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from store.questions import UNSAFE_PAIR_DISTANCE_M


@dataclass(frozen=True)
class UFONetConfig:
    """Every number that shapes UFONet. Saved inside each checkpoint, so a model can be rebuilt from it.

    Args:
        num_points: N, points the network sees per observation.
        num_presample: random sample taken from the masked cloud before voxelising.
        voxel_size: metres; preprocessing keeps one point per voxel and the backbone uses the same grid.
        min_points: below this many voxels after voxelising, the observation is rejected.
        backbone_voxel_size: metres; the backbone's level-0 grid, ``None`` for ``voxel_size`` (the paper).
            N = 4,000 points on a garment lie ~9 mm apart, so on a 2 mm grid the kernel-3 convolutions
            of the two finest levels find almost no neighbours (1.6 % and 6 % of the kernel measured)
            yet pay for every offset; a coarser grid is the tiny preset's shortcut.
        encoder_channels: channels of the four encoder levels (three stride-2 stages between them).
        decoder_channels: channels of the decoder at levels 0, 1, 2 (after the skip connection).
        first_kernel: kernel size of the first convolution.
        feature_dim: d, per-point backbone feature width (L2-normalised) and attention width.
        attention_layers, attention_heads: point self-attention on the backbone features.
        attention_keys: keys/values per layer; ``None`` attends to all N points (the paper), a number
            attends to that many evenly strided points (queries stay all N): the tiny preset's shortcut.
        dense_channels: MLP after attention, from feature_dim; its last width is F_d's.
        global_channels: per-point MLP from F_d before the max-pool; its last width is F_g's.
        head_hidden: hidden width of every per-point and classification head.
        pair_channels: embedding MLP of the pair scorer.
        num_candidates: K fling keypoint candidates.
        nocs_alpha: sharpness of exp(-alpha * |p_nocs - c_n|) mapping NOCS candidates to task space.
        feature_alpha: sharpness of exp(-alpha * |x_n - p|) interpolating features at a point (1/m).
        alignment_weight: the paper's beta, the weight of the alignment head in
            R_CA = (1 - beta) R_C + beta R_A. 0.3, so canonicalisation weighs 0.7, as the authors'
            released code (``(1 - w) R_A + w R_C`` with w = 0.7).
        learn_alignment_weight: predict beta per pair with a small MLP squashed into [0, 1]
            (the paper's real-world fine-tuning).
        smoothed_threshold: sigmoid(smoothed logit) above this sends the episode to folding.
        min_pair_distance: metres; candidate pairs closer than this are unsafe for two arms.
        preference_reaches_backbone: whether the preference loss trains the backbone or only the
            pair scorer (the authors detach, so False).
    """

    # input
    num_points: int = 4000
    num_presample: int = 20000
    voxel_size: float = 0.002
    min_points: int = 500
    # backbone
    backbone_voxel_size: float | None = None
    encoder_channels: tuple[int, int, int, int] = (64, 64, 128, 256)
    decoder_channels: tuple[int, int, int] = (64, 64, 128)
    first_kernel: int = 5
    feature_dim: int = 64
    # point self-attention and dense/global features
    attention_layers: int = 2
    attention_heads: int = 1
    attention_keys: int | None = None
    dense_channels: tuple[int, ...] = (128, 128)
    global_channels: tuple[int, ...] = (256, 1024)
    # heads
    head_hidden: int = 128
    pair_channels: tuple[int, ...] = (256, 128)
    num_candidates: int = 8
    nocs_alpha: float = 50.0
    feature_alpha: float = 50.0
    alignment_weight: float = 0.3
    learn_alignment_weight: bool = False
    # decisions
    smoothed_threshold: float = 0.1
    min_pair_distance: float = UNSAFE_PAIR_DISTANCE_M  # the store's, so the questions agree
    # training
    preference_reaches_backbone: bool = False

    def __post_init__(self) -> None:
        problems = self._problems()
        if problems:
            raise ValueError("invalid UFONetConfig: " + "; ".join(problems))

    def _problems(self) -> list[str]:
        p: list[str] = []
        if not 0 < self.min_points <= self.num_points <= self.num_presample:
            p.append(
                "need 0 < min_points <= num_points <= num_presample, got "
                f"{self.min_points}, {self.num_points}, {self.num_presample}"
            )
        if not self.voxel_size > 0:
            p.append(f"voxel_size={self.voxel_size} must be > 0")
        if self.backbone_voxel_size is not None and not self.backbone_voxel_size > 0:
            p.append(f"backbone_voxel_size={self.backbone_voxel_size} must be > 0 or None")
        if len(self.encoder_channels) != 4 or len(self.decoder_channels) != 3:
            p.append(
                f"encoder_channels={self.encoder_channels} needs 4 and decoder_channels="
                f"{self.decoder_channels} needs 3 entries"
            )
        widths = (*self.encoder_channels, *self.decoder_channels, *self.dense_channels,
                  *self.global_channels, *self.pair_channels, self.feature_dim, self.head_hidden)
        if any(w <= 0 for w in widths) or not self.dense_channels or not self.global_channels \
                or not self.pair_channels:
            p.append("every channel width must be positive and every MLP needs at least one layer")
        if self.first_kernel < 1 or self.first_kernel % 2 == 0:
            p.append(f"first_kernel={self.first_kernel} must be odd and >= 1")
        if self.attention_layers < 0 or self.attention_heads < 1 \
                or self.feature_dim % self.attention_heads:
            p.append(
                f"attention_layers={self.attention_layers} must be >= 0 and feature_dim="
                f"{self.feature_dim} divisible by attention_heads={self.attention_heads}"
            )
        if self.attention_keys is not None and not 0 < self.attention_keys <= self.num_points:
            p.append(f"attention_keys={self.attention_keys} must be in 1..num_points={self.num_points}")
        if self.num_candidates < 2:
            p.append(f"num_candidates={self.num_candidates} must be >= 2 to form a pair")
        if not 0.0 <= self.alignment_weight <= 1.0:
            p.append(f"alignment_weight={self.alignment_weight} must lie in [0, 1]")
        if not 0.0 < self.smoothed_threshold < 1.0:
            p.append(f"smoothed_threshold={self.smoothed_threshold} must lie in (0, 1)")
        if self.nocs_alpha <= 0 or self.feature_alpha <= 0 or self.min_pair_distance < 0:
            p.append(
                f"nocs_alpha={self.nocs_alpha}, feature_alpha={self.feature_alpha} must be > 0 and "
                f"min_pair_distance={self.min_pair_distance} >= 0"
            )
        return p

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe dict (tuples become lists); ``from_dict`` inverts it."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> UFONetConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown UFONetConfig fields: {unknown}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})

    def differences(self, other: UFONetConfig) -> dict[str, tuple[Any, Any]]:
        """Fields whose values differ, as ``name -> (self's, other's)``."""
        a, b = self.to_dict(), other.to_dict()
        return {k: (a[k], b[k]) for k in a if a[k] != b[k]}


# The authors' released configuration (ResUNet3D CHANNELS 64-64-128-256, transformer d=64 x 2 layers,
# fea_channels [64, 128, 128], global_nn_channels [128, 256, 1024], K = 8, alpha = 50, and
# R_CA = 0.7 R_C + 0.3 R_A: their deformable_weight 0.7 multiplies R_C, so the paper's beta is 0.3).
PAPER = UFONetConfig()

# Same code path, well under 1 M parameters: for tests, CI and the CPU demo (predict p50 <= 50 ms at N = 4,000
# on a 2-core CPU). Where its milliseconds went before these choices (1 thread, bench/policy_speed.py):
# the backbone on the 2 mm grid ~22 ms (8 mm grid: ~10 ms, see backbone_voxel_size);
# attention to 1,000 strided keys ~9 ms per layer (256 keys: ~3 ms; full 4,000 x 4,000: ~30 ms); a kernel-5
# first convolution ~10 ms of spconv per-offset work (125 offsets; kernel 3 shares the level-0 residual
# block's kernel map); a 64 -> 128 -> 256 global MLP over every point ~8 ms. The backbone's cost is
# per-offset bookkeeping, so narrower channels would save little.
TINY = UFONetConfig(
    backbone_voxel_size=0.008,
    encoder_channels=(16, 16, 32, 64),
    decoder_channels=(32, 32, 32),
    first_kernel=3,
    feature_dim=32,
    attention_layers=2,
    attention_keys=256,
    dense_channels=(64, 64),
    global_channels=(64, 128),
    head_hidden=64,
    pair_channels=(128, 64),
)

PRESETS: dict[str, UFONetConfig] = {"paper": PAPER, "tiny": TINY}


def get_config(name: str) -> UFONetConfig:
    """The named preset; ``ValueError`` naming the known ones otherwise."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown UFONet preset {name!r}; known: {sorted(PRESETS)}") from None
