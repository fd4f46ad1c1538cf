"""What the simulated annotator needs to answer a leased sample from ground truth.

A person judges a sample by looking at it; the simulated annotator (``learner.sim_annotator``)
judges it by rebuilding the simulator at the moment of the step: the garment's template
parameters (and the grid step the worker ran it with, when it overrode the garment's), the cloth's vertex positions when the camera saw it (``sim_state``), and the
ground-truth NOCS and mesh vertex of every observed point. This route hands those over for the
caller's *leased* sample only, so the simulated annotator takes the same path through the queue
as a person, and it is refused for samples that are not from the simulator.

    GET /api/sim/sample   X-Lease-Token, ?arrays=sim_state,xyz,...  -> garment, episode, arrays

Arrays travel as base64 of ``.npy`` bytes, so dtype and shape come with them at full precision
(the rollout oracle restores the cloth from ``sim_state``; float16 would move it millimetres).
"""

from __future__ import annotations

import base64
import io
from typing import Any

import numpy as np
from flask import Blueprint, current_app, jsonify, request

from app import store_of
from app.api import ANNOTATORS, leased_sample, wanted_arrays
from app.auth import role_required
from store.enums import Backend
from store.errors import Conflict
from store.models import Sample
from store.samples import load_arrays

bp = Blueprint("sim_api", __name__, url_prefix="/api/sim")

# arrays the worker logs in simulation (TEAM.md contract 3) that a ground-truth answer uses
SIM_ARRAYS = ("sim_state", "xyz", "rgb", "nocs", "vertex", "image", "depth", "mask")
DEFAULT_ARRAYS = "sim_state,xyz,nocs,vertex"


def encode_npy(array: np.ndarray) -> str:
    """Base64 of the array's ``.npy`` bytes (dtype and shape included)."""
    buffer = io.BytesIO()
    np.save(buffer, np.ascontiguousarray(array), allow_pickle=False)
    return base64.b64encode(buffer.getvalue()).decode()


def _simulated(row: Sample) -> dict[str, Any]:
    """The sample's garment template and episode recipe, or a Conflict saying why this sample
    cannot be rebuilt in the simulator."""
    episode = row.episode
    backend = episode.round.backend
    if backend is not Backend.sim:
        raise Conflict(f"sample {row.id} is not from the simulator (backend {backend.value})")
    if not episode.garment.template_params:
        raise Conflict(f"sample {row.id}: garment {episode.garment.name} has no simulator template")
    if "sim_state" not in row.blobs:
        raise Conflict(f"sample {row.id} was logged without a simulator state")
    return {
        "garment": {
            "id": episode.garment.id,
            "name": episode.garment.name,
            "category": episode.garment.category.value,
            "template_params": episode.garment.template_params,
        },
        "episode": {"id": episode.id, "seed": episode.seed, "init_recipe": episode.init_recipe,
                    "sim_spacing": episode.sim_spacing},
    }


@bp.get("/sample")
@role_required(*ANNOTATORS)
def sample():
    """Ground truth of the caller's leased sample: garment template, episode seed and recipe,
    the step's camera and metrics, and the requested arrays."""
    wanted = wanted_arrays(SIM_ARRAYS, DEFAULT_ARRAYS)
    _, row = leased_sample(request.headers.get("X-Lease-Token", ""))
    truth = _simulated(row)
    missing = [name for name in wanted if name not in row.blobs]
    if missing:
        raise Conflict(f"sample {row.id} has no array named {', '.join(missing)}")
    arrays = load_arrays(store_of(current_app)[1], row, wanted)
    return jsonify(
        sample_id=row.id,
        step=row.step,
        camera=row.camera,
        metrics_before=row.metrics_before,
        arrays={name: encode_npy(arrays[name]) for name in wanted},
        **truth,
    )
