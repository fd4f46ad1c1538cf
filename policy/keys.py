"""The names of UFONet's batch, outputs and targets, and of the per-point arrays a prediction logs.

Written once here (as LeRobot keeps its keys in ``utils/constants.py``) so that ``UFONet.forward``,
``Policy``, ``learner/losses.py``, the learner's datasets and the worker cannot drift apart on a
spelling. Plain strings, not an Enum: a ``str``-mixin Enum member hashes by its name, so it would
not find the same key written as a literal.
"""

from __future__ import annotations

# ---- the batch UFONet.forward takes
XYZ = "xyz"  # (B, N, 3) world frame, metres

# ---- what UFONet.forward returns (shapes in its docstring)
DENSE = "dense"
GLOBAL = "global"
NOCS = "nocs"  # per-point predicted NOCS (B, N, 3)
UNFOLD_LOGITS = "unfold_logits"
FOLD_LOGITS = "fold_logits"
SMOOTHED_LOGIT = "smoothed_logit"
CANDIDATES_NOCS = "candidates_nocs"
CANDIDATES_XYZ = "candidates_xyz"
CANDIDATE_LOGITS = "candidate_logits"
ACTION_POINTS = "action_points"  # (B, len(POINT_ACTIONS), pick/place, left/right arm, xyz)
R_C = "r_c"
R_A = "r_a"
R_CA = "r_ca"
ALIGNMENT_WEIGHT = "alignment_weight"  # beta of the paper: R_CA = (1 - beta) R_C + beta R_A
SIM_R_C = "sim_r_c"
SIM_R_A = "sim_r_a"
PREF_R_CA1 = "pref_r_ca1"
PREF_R_CA2 = "pref_r_ca2"

# ---- targets (UFONet.forward reads the pair targets; learner/losses.py reads them all)
ACTION = "action"  # (B,) learner.losses.ACTION_CODES
SMOOTHED = "smoothed"  # (B,) 0/1
NOCS_TARGET = "nocs"  # (B, N, 3) ground-truth NOCS of the N input points
FLING_NOCS = "fling_nocs"  # (B, 2, 3) left/right
FLING_XYZ = "fling_xyz"  # (B, 2, 3) left/right
POINTS_TARGET = "points"  # (B, 2, 2, 3) pick/place x left/right of the sample's own action
SIM_PAIRS = "sim_pairs"  # (B, P, 2, 3)
SIM_R_C_TARGET = "sim_r_c"  # (B, P)
SIM_R_A_TARGET = "sim_r_a"  # (B, P)
PREF_PAIRS1 = "pref_pairs1"  # (B, P, 2, 3)
PREF_PAIRS2 = "pref_pairs2"  # (B, P, 2, 3)
PREF_LABELS = "pref_labels"  # (B, P) learner.losses.COMPARISON_CODES

TARGETS: frozenset[str] = frozenset({
    ACTION, SMOOTHED, NOCS_TARGET, FLING_NOCS, FLING_XYZ, POINTS_TARGET, SIM_PAIRS, SIM_R_C_TARGET,
    SIM_R_A_TARGET, PREF_PAIRS1, PREF_PAIRS2, PREF_LABELS,
})

# ---- per-point arrays of a Prediction, logged as blobs beside the observation (not in to_dict)
PRED_NOCS = "pred_nocs"  # (N, 3) float32 predicted NOCS of the sampled points
PRED_INDEX = "pred_index"  # (N,) int32 index of each sampled point into the observation's xyz
PREDICTION_ARRAYS: tuple[str, ...] = (PRED_NOCS, PRED_INDEX)
