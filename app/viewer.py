"""The annotation page's 3D view: one viser server in the web process, one view per open page.

How a viser client is bound to a person (viser itself has no authentication):

1. Rendering ``/annotate`` opens a *view* for the logged-in user (``Viewer.open_view``): a
   random view id plus a bind token, ``{"u": user id, "v": view id}`` signed with the app's
   SECRET_KEY (itsdangerous, salt ``foldloop.viewer``) and valid for ``BIND_SECONDS``.
2. The page embeds the viser client in an iframe on the same host, viser's port, and tells
   that client to open its websocket at ``ws://<host>:<viser port>/?bind=<token>`` (viser's
   own ``?websocket=`` parameter). The page and viser are different origins (ports), so the
   token cannot travel through viser's localStorage; it travels in the websocket URL.
3. When the client connects, the server reads the handshake path of that websocket, checks
   the signature, the age and that the view still belongs to the signed user, and that the
   handshake carries that user's current login session (the browser sends the app's cookies to
   viser's port too: cookies ignore ports), and attaches the client to the view. A client
   without a valid token, or from another session, gets an empty scene saying so; so the
   iframe URL is of no use to anyone but the logged-in user who got it.
   Logging out closes the user's views (``close_views``) and empties their clients' scenes.
4. Only ``POST /api/view/<view>`` puts a sample into a view, and only after checking that the
   caller owns the view *and* holds a live lease on the sample. Every node is added to the
   client's own scene (``client.scene``), never the shared one, so no client ever receives
   another view's sample.

Clicks: ``client.scene.on_click`` gives a ray, not a hit point, so the server picks the cloud
point nearest the ray (``nearest_point``) when it lies within ``SNAP_RADIUS_M`` of the ray (a
click farther off the cloth is not taken, and the page is told why), or, for a place target (the
page says which points are), the point where the ray meets the table plane z = 0
(``View.target_point``). Candidate markers are clickable too (a click on one snaps to that candidate), and a click on a marker fires both the marker's and the scene's
callback, so the second report of the same ray is dropped (``View.click``). The page learns
about picked points by a long poll (``Viewer.wait_state``, served by ``app.annotate``): its
request waits until the view changes, so a click reaches the page as soon as viser reports
it instead of at the next poll. A waiting request holds one of the web server's threads, so at
most ``MAX_WAITING`` wait at once, and at most ``MAX_WAITING_PER_USER`` of one person's, so one
annotator with many pages open cannot take every slot and leave the others polling; a request
beyond either answers at once with ``retry_ms`` and the page asks again after ``BUSY_RETRY_MS``.
Of one person's requests, one for a view opened later takes the slot of one for a view opened
earlier (that one answers at once, with ``retry_ms``): a reloaded page opens a new view while
its old request, whose connection the browser closed, still waits on the server, and the new
page should not poll until that one times out. The page moves focus back to itself, so the
keyboard keeps working after a click in the iframe.

The view shows a sample only while its user holds a live lease on it: the long poll checks the
lease every ``LEASE_CHECK_S`` (``lease_held``), and so does a client that connects, so a lease
that expired, was submitted or was released empties the scene (``View.end_sample``).

On the wire (viser's websocket) a cloud is 6 bytes a point: float16 positions relative to the
centre of the cloud's bounding box (``wire_points``: within ``wire_error`` of the stored point,
a fraction of a millimetre for a garment), and its colours reduced to ``CLOUD_COLOURS``
(``colour_groups``), each group sent as one cloud of a single colour. A click is resolved
against the full-precision cloud on the server, so the wire's precision only moves the dot a
person aims at.

Markers and pairs are drawn lifted towards the camera along the line of sight to a plane
just above the cloud's highest point (``lifted``), so they show at the pixel of the point they
mark and nothing of the cloth, however it folds over that point, lies between them and the
camera; a pair's line, between two points of that plane, lies in it too.

Drawing waits for no request: ``show`` (a lease) and ``set_overlay`` (a judgement) change the
view's state and answer, and one drawing thread per viewer then draws the latest of what was
asked (``Viewer._draw_pending``). What a sample's scene needs (wire points, colour groups) is
built once per sample and process (``Scene``).

Scene names follow the data: ``/sample/<id>/cloud``, ``/sample/<id>/candidates/<k>``,
``/sample/<id>/overlay/...``.
"""

from __future__ import annotations

import hmac
import itertools
import logging
import secrets
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal
from urllib.parse import parse_qs, quote, urlsplit

import numpy as np
from itsdangerous import BadSignature, SignatureExpired, URLSafeTimedSerializer
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator
from sqlalchemy import select

from app.sample_cache import Cache
from policy.keys import PRED_INDEX, PRED_NOCS
from store import questions
from store.enums import LeaseStatus
from store.errors import Forbidden, InvalidInput, NotFound
from store.models import Lease, Sample, utcnow
from store.samples import load_arrays

if TYPE_CHECKING:
    from collections.abc import Callable

    import viser
    from websockets.http11 import Request

    from store.blobs import BlobStore
    from store.db import Database

log = logging.getLogger(__name__)

BIND_SALT = "foldloop.viewer"
BIND_SECONDS = 12 * 3600  # a working day; a page open longer is reloaded
VIEWS_PER_USER = 4  # older views of the same person are closed (old tabs)
# the same ray reported twice within this window is one click (marker + scene callbacks)
DUPLICATE_CLICK_S = 0.5
# among points this close to the ray (beyond the nearest), the one nearest the camera wins
RAY_SLACK_M = 0.004
# a click for a point on the cloth snaps to the cloud point nearest its ray only when that point
# lies this close to the ray (a few of the cloud's dots); a click farther off is not taken
SNAP_RADIUS_M = 0.02
# the camera: viser's vertical field of view, and the share of it the cloud's bounds fill
VIEW_FOV_RAD = np.deg2rad(75.0)
FRAME_FILL = 0.85

COLOURS = {
    "A": (255, 140, 0),  # orange: the pair shown first
    "B": (230, 0, 170),  # magenta: the pair shown second
    "pick": (40, 210, 70),  # green: the annotator's points
    "candidate": (245, 245, 245),  # white: the model's candidates
}
MARKER_RADIUS_M = 0.016
# markers are lifted along their line of sight to this far above the cloud's highest point
MARKER_CLEARANCE_M = MARKER_RADIUS_M + 0.004
# ... or, with the camera not above that plane (orbited low), this share of the way to the camera
LIFT_FRACTION = 0.15
# the long poll: how long a request waits for a change, how many wait at once (each holds one of
# the web server's threads: ``foldloop web`` runs 8), and when a page turned away asks again
LONG_POLL_S = 20.0
MAX_WAITING = 4
MAX_WAITING_PER_USER = 1
BUSY_RETRY_MS = 1000
LEASE_CHECK_S = 1.0  # how often a waiting request checks that the view's sample is still leased
SCENE_BYTES = 128 * 2**20  # the scenes kept (Scene): about 150 of 20k points
FIT_COLOURS = 3000  # colours the palette is fitted on (colour_groups)
CLOUD_COLOURS = 16  # colours of a cloud on the wire (one single-colour cloud each)
NOCS_CELL_M = 0.02  # a point the model did not see takes the NOCS its neighbours in this top-view cell got
UNKNOWN_GREY = (150, 150, 150)  # a point with no predicted NOCS near it
NO_NOCS = "this sample has no predicted NOCS (no model predicted it, or the model kept none)"
# pair A's labels above their marker, B's below, so two pairs that share a candidate do not
# print "A L" over "B L"
LABEL_OFFSETS = {"A": (0.0, 0.03, 0.02), "B": (0.0, -0.03, 0.02)}

Point = tuple[float, float, float]
_view_serials = itertools.count()  # the order views were opened in, for the long poll's slots


class OverlayPair(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    name: Literal["A", "B"]
    xyz: tuple[Point, Point]


class Overlay(BaseModel):
    """What the page is asking about: the points picked so far (and how many it wants), and
    the pairs of the comparison on screen."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    points: list[Point] = Field(default_factory=list, max_length=4)
    labels: list[str] = Field(default_factory=list, max_length=4)
    capacity: int = Field(default=0, ge=0, le=4)
    pairs: list[OverlayPair] = Field(default_factory=list, max_length=2)
    show_candidates: bool = False
    # indices of the points that are place targets: a click for one meets the table plane
    table_targets: list[int] = Field(default_factory=list, max_length=4)
    # the cloud in its camera colours, or by the model's predicted NOCS (as the paper's figures)
    colour: Literal["rgb", "nocs"] = "rgb"

    @field_validator("labels")
    @classmethod
    def _short(cls, value: list[str]) -> list[str]:
        return [label[:24] for label in value]


def parse_overlay(data: object) -> Overlay:
    try:
        return Overlay.model_validate(data)
    except ValidationError as error:
        raise InvalidInput(f"invalid overlay: {error.errors()[0]['msg']}") from None


def nearest_point(xyz: np.ndarray, origin: np.ndarray, direction: np.ndarray) -> int:
    """Index of the world-frame cloud point a click ray hits: the point nearest the ray in
    front of the camera, preferring, among points within RAY_SLACK_M of that distance, the one
    nearest the camera (the visible surface, not the layer under it).

    xyz (N, 3), origin (3,) and direction (3,) are in the world frame."""
    if xyz.ndim != 2 or xyz.shape[1] != 3 or len(xyz) == 0:
        raise ValueError(f"xyz must be (N, 3) with N > 0, got {xyz.shape}")
    direction = np.asarray(direction, np.float64) / np.linalg.norm(direction)
    offset = xyz.astype(np.float64) - np.asarray(origin, np.float64)  # (N, 3)
    along = offset @ direction  # (N,) distance along the ray
    across = np.linalg.norm(offset - along[:, None] * direction, axis=1)  # (N,)
    across[along <= 0] = np.inf
    near = across <= across.min() + RAY_SLACK_M
    return int(np.flatnonzero(near)[np.argmin(along[near])])


def ray_distance(point: np.ndarray, origin: np.ndarray, direction: np.ndarray) -> float:
    """Metres from a world-frame point (3,) to the click ray from ``origin`` (3,) along
    ``direction`` (3,): how far off the cloth a click landed when it snapped to that point."""
    direction = np.asarray(direction, np.float64) / np.linalg.norm(direction)
    offset = np.asarray(point, np.float64) - np.asarray(origin, np.float64)
    return float(np.linalg.norm(offset - (offset @ direction) * direction))


def framing(xyz: np.ndarray, fov: float = VIEW_FOV_RAD) -> tuple[np.ndarray, np.ndarray]:
    """Where the camera looks from (3,) and at (3,) so the whole cloud xyz (N, 3, world frame)
    is in view: straight down on the centre of its bounding box (not its mean point, which a
    lopsided cloud, a sleeve flung far out, pulls away from the middle), from high enough that
    the bounds fill FRAME_FILL of the vertical field of view ``fov`` (radians). The view is at
    least as wide as it is tall, so fitting the longer side into the height fits both."""
    low, high = xyz.min(axis=0).astype(np.float64), xyz.max(axis=0).astype(np.float64)
    centre = (low + high) / 2
    half = float(max(high[0] - low[0], high[1] - low[1])) / 2
    height = high[2] + max(half, 0.05) / (np.tan(fov / 2) * FRAME_FILL)
    # a hair off vertical: looking straight down along the up direction leaves the view's roll undefined
    eye = np.array([centre[0], centre[1] - 0.02, height], np.float64)
    return eye, np.array([centre[0], centre[1], 0.0], np.float64)


def wire_points(xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """What viser sends of a cloud's positions: the centre of its bounding box (3,) and the
    points relative to it as float16 (N, 3), so the rounding depends on the cloud's size, not
    on where it lies on the table. xyz (N, 3) in the world frame."""
    centre = (xyz.min(axis=0) + xyz.max(axis=0)) / 2
    return centre.astype(np.float64), (xyz - centre).astype(np.float16)


def wire_error(xyz: np.ndarray) -> float:
    """Metres a point of ``wire_points`` lies at most from the stored point, per axis: float16
    keeps 11 significant bits, so half a unit of the last place is 2^-11 of the largest offset."""
    centre, _ = wire_points(xyz)
    return float(np.abs(xyz - centre).max()) * 2.0**-11


def colour_groups(rgb: np.ndarray, groups: int = CLOUD_COLOURS, iterations: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """The cloud's colours reduced to at most ``groups`` (k-means from colours spread over the
    brightness range, fitted on at most FIT_COLOURS of them spread over the cloud: a sixth of
    a 20k cloud's work, and the palette of a few thousand colours is the whole cloud's): the
    palette (G, 3) uint8 and each point's entry in it (N,). rgb (N, 3) uint8."""
    colours = rgb.astype(np.float32)  # (N, 3)
    fit = colours[:: max(1, len(colours) // FIT_COLOURS)]  # (M, 3)
    order = np.argsort(fit.sum(axis=1))
    palette = fit[order[np.linspace(0, len(order) - 1, min(groups, len(order))).astype(int)]]  # (G, 3)
    for _ in range(iterations):
        labels = np.argmin(((fit[:, None, :] - palette[None]) ** 2).sum(axis=-1), axis=1)  # (M,)
        counts = np.bincount(labels, minlength=len(palette))  # (G,)
        sums = np.stack([np.bincount(labels, fit[:, c], minlength=len(palette)) for c in range(3)], axis=1)
        palette = np.where(counts[:, None] > 0, sums / np.maximum(counts, 1)[:, None], palette)
    palette = np.clip(palette.round(), 0, 255)
    labels = np.argmin(((colours[:, None, :] - palette[None]) ** 2).sum(axis=-1), axis=1)  # (N,) every point
    return palette.astype(np.uint8), labels


def spread_nocs(xyz: np.ndarray, index: np.ndarray, point_nocs: np.ndarray) -> np.ndarray:
    """The predicted NOCS of every cloud point (N, 3): the points the model saw (rows ``index``
    (M,) of xyz (N, 3), NOCS ``point_nocs`` (M, 3)) their own, every other point the mean of
    the seen points in its NOCS_CELL_M top-view cell; NaN where that cell has none."""
    cells = np.floor((xyz[:, :2] - xyz[:, :2].min(axis=0)) / NOCS_CELL_M).astype(np.int64)  # (N, 2)
    keys = cells[:, 0] * (cells[:, 1].max() + 1) + cells[:, 1]  # (N,)
    seen = keys[index]  # (M,)
    counts = np.bincount(seen, minlength=keys.max() + 1)
    sums = np.stack([np.bincount(seen, point_nocs[:, c], minlength=keys.max() + 1) for c in range(3)], axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        nocs = (sums / counts[:, None])[keys]  # (N, 3), NaN in empty cells
    nocs[index] = point_nocs
    return nocs.astype(np.float32)


def nocs_colours(nocs: np.ndarray) -> np.ndarray:
    """NOCS (N, 3) in [0, 1] as colours (N, 3) uint8, x -> red, y -> green, z -> blue; grey where NaN."""
    known = np.isfinite(nocs).all(axis=1)
    colours = np.tile(np.array(UNKNOWN_GREY, np.uint8), (len(nocs), 1))
    colours[known] = (np.clip(nocs[known], 0, 1) * 255).round().astype(np.uint8)
    return colours


def lifted(points: np.ndarray, eye: np.ndarray, top: float) -> np.ndarray:
    """Points (..., 3) moved along their line of sight towards the camera at ``eye`` (3,) up to
    the plane MARKER_CLEARANCE_M above ``top`` (the cloud's highest z): on the same pixel, and
    with nothing of the cloud between them and a camera above that plane, however the cloth
    folds over them (a fixed share of the way left a marker under a fold higher than that
    share). A point already above the plane stays; with the camera not above it, points move
    LIFT_FRACTION of the way."""
    points, eye = np.asarray(points, np.float64), np.asarray(eye, np.float64)
    plane = top + MARKER_CLEARANCE_M
    if eye[2] <= plane:
        return points + LIFT_FRACTION * (eye - points)
    share = np.clip((plane - points[..., 2:]) / (eye[2] - points[..., 2:]), 0.0, 1.0)  # (..., 1)
    return points + share * (eye - points)


@dataclass
class Scene:
    """What the view draws of one sample, built once per sample and process (a sample's
    cloud never changes): the cloud on the wire (``wire_points``), the camera's framing, and
    the colour groups of each colouring (``colour_groups``, k-means over every point: the
    dearest part of drawing a cloud), each made at its first use. Guarded by ``lock``."""

    xyz: np.ndarray  # (N, 3) float32 world frame
    rgb: np.ndarray  # (N, 3) uint8
    nocs: np.ndarray | None  # (N, 3) float32 predicted NOCS of each point (NaN: unknown), if any
    offset: np.ndarray = field(init=False)  # (3,) the wire's centre
    points: np.ndarray = field(init=False)  # (N, 3) float16 relative to it
    groups: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)  # colouring -> (palette, labels)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def __post_init__(self) -> None:
        self.offset, self.points = wire_points(self.xyz)

    def colours(self, colour: str) -> tuple[np.ndarray, np.ndarray]:
        """The palette (G, 3) and each point's entry (N,) of the cloud coloured by ``colour``
        ("rgb", or "nocs" when the scene has NOCS)."""
        with self.lock:
            if colour not in self.groups:
                self.groups[colour] = colour_groups(nocs_colours(self.nocs) if colour == "nocs" else self.rgb)
            return self.groups[colour]


@dataclass
class View:
    """One annotation page's 3D view; all fields are guarded by ``lock``."""

    id: str
    user_id: int
    created: float = field(default_factory=time.time)
    serial: int = field(default_factory=lambda: next(_view_serials))  # later views have higher ones
    client: Any = None  # viser.ClientHandle once the iframe connected
    sample_id: int | None = None
    xyz: np.ndarray | None = None  # (N, 3) float32 world frame
    rgb: np.ndarray | None = None  # (N, 3) uint8
    nocs: np.ndarray | None = None  # (N, 3) float32 predicted NOCS of each point (NaN: unknown), if any
    scene: Scene | None = None  # the sample's scene, shared with every view of the same sample
    lease_checked: tuple[str, float] | None = None  # (lease token, monotonic time) last found live for sample_id
    draw_pending: bool = False  # a drawing of this view is queued (Viewer._draw_pending) ...
    sample_pending: bool = False  # ... and it must draw the sample (a new one was shown)
    recolour_pending: bool = False  # ... and it must redraw the cloud in new colours
    candidates: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))  # (K, 3)
    overlay: Overlay = field(default_factory=Overlay)
    points: list[Point] = field(default_factory=list)
    version: int = 0
    last_click: tuple[tuple[float, ...], float, bool] | None = None  # (ray, time, snapped)
    click_refusal: str | None = None  # why the last click was not taken, until one is
    eye: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))  # (3,) camera, as last seen
    nodes: dict[str, Any] = field(default_factory=dict)  # "sample", "overlay" frames, "notice" label
    candidate_nodes: list[Any] = field(default_factory=list)
    lock: threading.RLock = field(default_factory=threading.RLock)
    changed: threading.Condition = field(init=False)  # notified at every new version (the long poll)

    def __post_init__(self) -> None:
        self.changed = threading.Condition(self.lock)

    def on_top(self, points: np.ndarray) -> np.ndarray:
        """Where markers for points (..., 3) are drawn: ``lifted`` for this view's camera and cloud."""
        return lifted(points, self.eye, float(self.xyz[:, 2].max()))

    def bump(self) -> None:
        """A new version of what the page sees; wakes the page's waiting request."""
        with self.changed:  # view.lock, re-entered where the caller holds it
            self.version += 1
            self.changed.notify_all()

    def end_sample(self, why: str) -> None:
        """Stop showing the sample (its lease ended): the scene is emptied and says why."""
        if self.client is not None:
            for name in ("sample", "notice"):
                if name in self.nodes:
                    self.nodes.pop(name).remove()
            self.nodes.pop("overlay", None)  # removed with their parent
            self.nodes.pop("cloud", None)
            self.nodes["notice"] = self.client.scene.add_label("/notice", why, position=(0.0, 0.0, 0.0))
            self.client.flush()
        self.candidate_nodes = []
        self.sample_id = self.xyz = self.rgb = self.nocs = self.scene = None
        self.lease_checked = None
        self.candidates = np.zeros((0, 3), np.float32)
        self.points, self.overlay, self.last_click, self.click_refusal = [], Overlay(), None, None
        self.bump()

    def click(self, ray: tuple[float, ...], point: Point, *, snapped: bool) -> bool:
        """Add a picked point; False when the click is a duplicate or no point is wanted.
        A marker's report of a click the scene already reported replaces that point with
        the marker's exact position."""
        now = time.time()
        duplicate = (
            self.last_click is not None
            and now - self.last_click[1] < DUPLICATE_CLICK_S
            and np.allclose(self.last_click[0], ray, atol=1e-9)
        )
        if duplicate:
            if not snapped or self.last_click[2] or not self.points:
                return False
            self.points[-1] = point
        elif len(self.points) < self.overlay.capacity:
            self.points.append(point)
        else:
            return False
        self.last_click = (ray, now, snapped)
        self.click_refusal = None
        self.bump()
        return True

    def target_point(self, index: int, origin: np.ndarray, direction: np.ndarray) -> Point | str:
        """Where a click ray puts point ``index``, or why the click is not taken: a place target
        where the ray meets the table plane (z = 0), so a target on the bare table can be given;
        any other point on the cloud point nearest the ray, when that point lies within
        SNAP_RADIUS_M of it (a click on the bare table is not moved onto the cloth far away)."""
        if index in self.overlay.table_targets:
            origin, direction = np.asarray(origin, np.float64), np.asarray(direction, np.float64)
            if direction[2] >= 0 or origin[2] <= 0:
                return "the click does not meet the table; click on the cloth or the table"
            hit = origin + (-origin[2] / direction[2]) * direction
            return (float(hit[0]), float(hit[1]), 0.0)
        if self.xyz is None:
            return "no cloud is shown"
        nearest = self.xyz[nearest_point(self.xyz, origin, direction)]
        off = ray_distance(nearest, origin, direction)
        if off > SNAP_RADIUS_M:
            return (f"the click is {100 * off:.0f} cm off the cloth (a click snaps to it within "
                    f"{100 * SNAP_RADIUS_M:.0f} cm); click on the garment")
        return tuple(float(value) for value in nearest)

    def refuse_click(self, why: str) -> None:
        """A click that was not taken: the page says why (``state``'s ``click_refusal``)."""
        self.click_refusal = why
        self.bump()

    def state(self) -> dict[str, Any]:
        """What the page polls: the picked points and, per point, why the store would refuse
        it (``store.questions.point_problems``; None where it is accepted), so the page shows
        a bad click next to its point as it is made instead of at submit."""
        problems = (questions.point_problems(self.points, self.xyz, self.overlay.table_targets)
                    if self.points and self.xyz is not None else [])
        nocs = self.overlay.colour == "nocs" and self.nocs is not None
        return {
            "view": self.id,
            "version": self.version,
            "connected": self.client is not None,
            "sample_id": self.sample_id,
            "points": [list(point) for point in self.points],
            "problems": problems,
            "colour": "nocs" if nocs else "rgb",
            "click_refusal": self.click_refusal,
            "colour_note": NO_NOCS if self.overlay.colour == "nocs" and not nocs and self.sample_id is not None else None,
        }


def handshake_request(server: viser.ViserServer, client_id: int) -> Request | None:
    """The websocket handshake (its ``path`` and ``headers``) of a connected viser client, or
    None once it has gone. viser has no public API for it, so this is the one place that reads
    viser's private state, as viser 1.1.1 keeps it (pinned in pyproject.toml; the contract test
    in tests/app/test_annotate.py fails on a viser that keeps it elsewhere)."""
    try:
        connections = server._websock_server._live_connections
    except AttributeError:
        raise RuntimeError("this viser version keeps no websocket handshakes where FoldLoop reads them; "
                           "the 3D view cannot bind clients (install the pinned viser)") from None
    connection = connections.get(client_id)
    return None if connection is None else connection.request


@dataclass(eq=False)
class _Wait:
    """One waiting long poll. ``turned_out`` (guarded by ``view.lock``) is set when a request of
    the same person for a later view takes its slot."""

    view: View
    turned_out: bool = False


class Viewer:
    """The views of one web process and the viser server that draws them."""

    def __init__(self, server: viser.ViserServer, secret_key: str, *, bind_seconds: int = BIND_SECONDS,
                 session_user: Callable[[str], int | None] | None = None,
                 lease_held: Callable[[int, int], bool] | None = None,
                 nocs_of: Callable[[int, np.ndarray], np.ndarray | None] | None = None,
                 max_waiting: int = MAX_WAITING, max_waiting_per_user: int = MAX_WAITING_PER_USER) -> None:
        """``session_user`` maps a handshake's Cookie header to the user of its current login
        session (``app.security.cookie_session_user``); None skips that check. ``lease_held(user
        id, sample id)`` says whether that user holds a live lease on that sample; None skips
        that check. ``nocs_of(sample id, xyz)`` gives the predicted NOCS of each point (N, 3)
        or None (``nocs_loader``). At most ``max_waiting`` long polls wait at once, at most
        ``max_waiting_per_user`` of them one user's."""
        handshake_request(server, -1)  # fail now, not at the first client, on a viser that hides it
        self.server = server
        self._serializer = URLSafeTimedSerializer(secret_key, salt=BIND_SALT)
        self._bind_seconds = bind_seconds
        self._session_user = session_user
        self._lease_held = lease_held
        self._nocs_of = nocs_of
        self._max_waiting, self._max_waiting_per_user = max_waiting, max_waiting_per_user
        self._waits: dict[int, list[_Wait]] = {}  # per user, guarded by _waits_lock
        self._waits_lock = threading.Lock()
        self._views: dict[str, View] = {}
        self._lock = threading.Lock()
        self._scenes: Cache[Scene] = Cache(SCENE_BYTES, size=lambda scene: scene.xyz.nbytes * 3)
        # the overlays the pages ask for are drawn here, after their requests are answered
        self._drawer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="viewer-draw")
        server.on_client_connect(self._connected)
        server.on_client_disconnect(self._disconnected)

    @property
    def port(self) -> int:
        return self.server.get_port()

    # --- binding -------------------------------------------------------------------------

    def open_view(self, user_id: int) -> tuple[str, str]:
        """A new view for this user and its bind token; the user's oldest views beyond
        VIEWS_PER_USER are closed."""
        view = View(id=secrets.token_urlsafe(12), user_id=user_id)
        with self._lock:
            self._views[view.id] = view
            mine = sorted((v for v in self._views.values() if v.user_id == user_id), key=lambda v: v.created)
            for old in mine[:-VIEWS_PER_USER]:
                del self._views[old.id]
        token = self._serializer.dumps({"u": user_id, "v": view.id})
        log.info("opened 3D view %s for user %d", view.id, user_id)
        return view.id, token

    def client_url(self, host: str, token: str, scheme: str = "http") -> str:
        """The iframe source: viser's page on ``host`` (no port), told to connect with the token."""
        websocket = f"{'wss' if scheme == 'https' else 'ws'}://{host}:{self.port}/?bind={token}"
        return f"{scheme}://{host}:{self.port}/?websocket={quote(websocket, safe='')}&hideViserLogo"

    def view_for_token(self, token: str) -> View:
        """The view a bind token names, if the token is genuine, fresh and still its owner's."""
        try:
            claims = self._serializer.loads(token, max_age=self._bind_seconds)
        except SignatureExpired:
            raise Forbidden("the 3D view's token expired; reload the annotation page") from None
        except BadSignature:
            raise Forbidden("the 3D view's token is not genuine") from None
        with self._lock:
            view = self._views.get(claims.get("v"))
        if view is None or view.user_id != claims.get("u"):
            raise Forbidden("this 3D view was closed; reload the annotation page")
        return view

    def _handshake_token(self, client: viser.ClientHandle) -> str:
        request = handshake_request(self.server, client.client_id)
        if request is None:
            return ""
        return parse_qs(urlsplit(request.path).query).get("bind", [""])[0]

    def _check_session(self, client: viser.ClientHandle, view: View) -> None:
        """Refuse a handshake that does not carry the view's user's current login session."""
        if self._session_user is None:
            return
        request = handshake_request(self.server, client.client_id)
        cookie = request.headers.get("Cookie", "") if request is not None else ""
        if self._session_user(cookie) != view.user_id:
            raise Forbidden("this 3D view belongs to another login session; log in and reload the page")

    def _connected(self, client: viser.ClientHandle) -> None:
        client.gui.configure_theme(show_logo=False, show_share_button=False)
        client.gui.main_panel.minimize()
        client.scene.set_up_direction("+z")
        # viser's default light casts shadows in 3 cascades: every frame renders 3 shadow maps
        # and shades against them. Nothing here needs a shadow, and with software WebGL (no GPU)
        # they cost a click 2,057 -> 1,394 ms (bench.browser_annotation, click -> point registered p50)
        client.scene.configure_default_lights(cast_shadow=False)
        try:
            view = self.view_for_token(self._handshake_token(client))
            self._check_session(client, view)
        except Forbidden as error:
            log.warning("viser client %d refused: %s", client.client_id, error)
            client.scene.add_label("/refused", str(error), position=(0.0, 0.0, 0.0))
            return
        with view.lock:
            view.client, view.nodes, view.candidate_nodes = client, {}, []
            client.scene.on_click()(lambda event: self._scene_click(view, event))
            self._check_lease(view)
            self._draw_sample(view)
            self._draw_overlay(view)
            view.bump()
        log.info("viser client %d bound to view %s (user %d)", client.client_id, view.id, view.user_id)

    def _disconnected(self, client: viser.ClientHandle) -> None:
        with self._lock:
            views = [view for view in self._views.values() if view.client is client]
        for view in views:
            with view.lock:
                view.client = None
                view.nodes, view.candidate_nodes = {}, []
                view.bump()

    # --- what the page asks for ---------------------------------------------------------

    def _own(self, view_id: str, user_id: int) -> View:
        with self._lock:
            view = self._views.get(view_id)
        if view is None:
            raise NotFound("no such 3D view; reload the annotation page")
        if view.user_id != user_id:
            raise Forbidden("this 3D view belongs to someone else")
        return view

    def close_views(self, user_id: int) -> int:
        """Logout: close every view of this user and empty the scenes of their clients, so
        nothing more is streamed and their bind tokens stop working; how many were closed."""
        with self._lock:
            mine = [view for view in self._views.values() if view.user_id == user_id]
            for view in mine:
                del self._views[view.id]
        for view in mine:
            with view.lock:
                if view.client is not None:
                    view.client.scene.reset()
                    view.client.scene.add_label("/closed", "logged out", position=(0.0, 0.0, 0.0))
                view.client, view.nodes, view.candidate_nodes = None, {}, []
                view.xyz = view.rgb = view.sample_id = view.scene = None
                view.lease_checked = None
                view.bump()  # a page waiting on this view hears of it now
        return len(mine)

    def check_owner(self, view_id: str, user_id: int) -> None:
        self._own(view_id, user_id)

    def sample_of(self, view_id: str) -> int | None:
        with self._lock:
            view = self._views.get(view_id)
        return None if view is None else view.sample_id

    def show(self, view_id: str, user_id: int, sample_id: int, xyz: np.ndarray, rgb: np.ndarray,
             candidates: np.ndarray) -> None:
        """Put a sample in a view. The caller has checked the user's lease on it. The view
        holds it at once (clicks, the state); it is drawn after the caller's reply
        (``_draw_pending``). xyz (N, 3) float32 and candidates (K, 3) in the world frame, rgb
        (N, 3) uint8."""
        if xyz.ndim != 2 or xyz.shape[1] != 3 or rgb.shape != xyz.shape or candidates.shape[-1:] != (3,):
            raise ValueError(f"xyz, rgb must be (N, 3) and candidates (K, 3): {xyz.shape}, {rgb.shape}, {candidates.shape}")
        view = self._own(view_id, user_id)
        with view.lock:
            for name in ("sample", "notice"):
                if name in view.nodes:
                    view.nodes.pop(name).remove()
            view.nodes.pop("overlay", None)  # removed with their parent
            view.nodes.pop("cloud", None)
            view.scene = self._scenes.get(sample_id, lambda: Scene(
                xyz, rgb, self._nocs_of(sample_id, xyz) if self._nocs_of is not None else None))
            view.sample_id, view.candidates, view.lease_checked = sample_id, candidates, None
            view.xyz, view.rgb, view.nocs = view.scene.xyz, view.scene.rgb, view.scene.nocs
            view.points, view.overlay, view.last_click, view.click_refusal = [], Overlay(), None, None
            view.bump()
            view.sample_pending = True  # drawn after the lease's reply (_draw_pending)
            self._queue_draw(view)

    def lease_checked(self, view_id: str, user_id: int, token: str) -> None:
        """The caller found ``token`` a live lease of this user on the view's sample, now."""
        view = self._own(view_id, user_id)
        with view.lock:
            if view.sample_id is not None:
                view.lease_checked = (token, time.monotonic())

    def shows_lease(self, view_id: str, user_id: int, token: str) -> bool:
        """Whether the view shows the sample of lease ``token`` and found it live within the
        last LEASE_CHECK_S: then a judgement's overlay needs no look-up of the lease (one a
        second, not one a judgement). A lease that ends is seen within LEASE_CHECK_S as
        before: the page's long poll checks it that often and empties the view (``_check_lease``)."""
        view = self._own(view_id, user_id)
        with view.lock:
            checked = view.lease_checked
            return (view.sample_id is not None and checked is not None
                    and hmac.compare_digest(checked[0], token) and time.monotonic() - checked[1] < LEASE_CHECK_S)

    def set_overlay(self, view_id: str, user_id: int, overlay: Overlay) -> dict[str, Any]:
        """Take the page's points (undo, accepting the model's points) and what to draw; the
        view's state, before it is drawn (``_draw_pending``)."""
        view = self._own(view_id, user_id)
        with view.lock:
            recolour = overlay.colour != view.overlay.colour
            view.overlay = overlay
            if [list(p) for p in view.points] != [list(p) for p in overlay.points]:
                view.points = list(overlay.points)
                view.click_refusal = None  # undone or accepted: the refused click is old news
                view.bump()
            view.recolour_pending |= recolour
            self._queue_draw(view)
            return view.state()

    def _queue_draw(self, view: View) -> None:
        """Have the drawing thread draw the view as it then is (caller holds view.lock): one
        drawing in the queue per view, which draws the latest of what was asked meanwhile."""
        if not view.draw_pending:
            view.draw_pending = True
            self._drawer.submit(self._draw_pending, view)

    def wait_drawn(self, timeout: float = 30.0) -> None:
        """Return once every overlay asked for so far is drawn (tests and benches)."""
        self._drawer.submit(lambda: None).result(timeout=timeout)

    def _draw_pending(self, view: View) -> None:
        """Draw what was last asked for (a new sample by ``show``, an overlay by
        ``set_overlay``), after the request that asked was answered: a lease's reply does not
        wait for its cloud to be drawn, nor a judgement's for its pair, and what was asked
        while this drawing waited is drawn once, as the last of it."""
        try:
            with view.lock:
                view.draw_pending = False
                sample, view.sample_pending = view.sample_pending, False
                recolour, view.recolour_pending = view.recolour_pending, False
                if sample:
                    self._draw_sample(view)
                elif recolour and view.client is not None and "sample" in view.nodes:
                    with view.client.atomic():
                        self._draw_cloud(view)
                self._draw_overlay(view)
        except Exception:  # noqa: BLE001 - a failed drawing must not end the drawing thread
            log.exception("3D view %s: drawing the overlay failed", view.id)

    def state(self, view_id: str, user_id: int) -> dict[str, Any]:
        view = self._own(view_id, user_id)
        with view.lock:
            return view.state()

    def wait_state(self, view_id: str, user_id: int, after: int, *, timeout: float = LONG_POLL_S) -> dict[str, Any]:
        """The long poll: the view's state once its version is no longer ``after`` (a click,
        a connection, a new or ended sample), or after ``timeout`` seconds unchanged. While it
        waits it checks every LEASE_CHECK_S that the sample is still leased. When it gets no
        slot (``_take_slot``), or loses its slot to the same user's request for a later view,
        it answers at once, with ``retry_ms`` for the page's next try."""
        view = self._own(view_id, user_id)
        wait = _Wait(view)
        if not self._take_slot(user_id, wait):
            with view.lock:
                return {**view.state(), "retry_ms": BUSY_RETRY_MS}
        try:
            deadline = time.monotonic() + timeout
            with view.lock:
                while view.version == after and not wait.turned_out and (left := deadline - time.monotonic()) > 0:
                    view.changed.wait(min(left, LEASE_CHECK_S))
                    self._check_lease(view)
                state = view.state()
                return {**state, "retry_ms": BUSY_RETRY_MS} if wait.turned_out else state
        finally:
            with self._waits_lock:
                mine = self._waits.get(user_id, [])
                if wait in mine:  # not when turned out: the request that took the slot holds it now
                    mine.remove(wait)
                if not mine:
                    self._waits.pop(user_id, None)

    def _take_slot(self, user_id: int, wait: _Wait) -> bool:
        """A slot for ``wait``: a free one while fewer than MAX_WAITING wait and fewer than
        MAX_WAITING_PER_USER of them are this user's; else the slot of this user's wait on their
        earliest view when that view is not later than this one (that wait is turned out); else none."""
        turned_out = None
        with self._waits_lock:
            mine = self._waits.get(user_id, [])
            if len(mine) >= self._max_waiting_per_user:
                earliest = min(mine, key=lambda other: other.view.serial)
                if earliest.view.serial > wait.view.serial:
                    return False
                mine.remove(earliest)
                turned_out = earliest
            elif sum(len(waits) for waits in self._waits.values()) >= self._max_waiting:
                return False
            self._waits.setdefault(user_id, mine).append(wait)
        if turned_out is not None:
            with turned_out.view.changed:  # its view.lock
                turned_out.turned_out = True
                turned_out.view.changed.notify_all()
        return True

    def _check_lease(self, view: View) -> None:
        """End the view's sample when its user no longer holds a live lease on it (caller holds view.lock)."""
        if view.sample_id is not None and self._lease_held is not None \
                and not self._lease_held(view.user_id, view.sample_id):
            log.info("3D view %s: the lease on sample %d ended", view.id, view.sample_id)
            view.end_sample("the lease on this sample ended")

    # --- clicks -------------------------------------------------------------------------

    def _scene_click(self, view: View, event: Any) -> None:
        with view.lock:
            view.eye = np.asarray(event.ray_origin, np.float64)  # where the person looks from now
            if view.xyz is None or view.overlay.capacity == 0:
                return
            point = view.target_point(len(view.points), np.asarray(event.ray_origin), np.asarray(event.ray_direction))
            if isinstance(point, str):
                log.info("3D view %s: a click on sample %s not taken: %s", view.id, view.sample_id, point)
                view.refuse_click(point)
                return
            ray = (*event.ray_origin, *event.ray_direction)
            if view.click(ray, point, snapped=False):
                self._draw_overlay(view)

    def _candidate_click(self, view: View, k: int, event: Any) -> None:
        with view.lock:
            if view.overlay.capacity == 0 or k >= len(view.candidates):
                return
            point = tuple(float(value) for value in view.candidates[k])
            ray = (*event.ray_origin, *event.ray_direction)
            if view.click(ray, point, snapped=True):
                self._draw_overlay(view)

    # --- drawing (callers hold view.lock) --------------------------------------------------

    def _draw_sample(self, view: View) -> None:
        client = view.client
        if client is None or view.xyz is None:
            return
        root = f"/sample/{view.sample_id}"
        view.eye, look_at = framing(view.xyz)
        with client.atomic():
            view.nodes["sample"] = client.scene.add_frame(root, show_axes=False)
            self._draw_cloud(view)
            view.candidate_nodes = []
            for k, candidate in enumerate(view.on_top(view.candidates)):
                marker = client.scene.add_icosphere(f"{root}/candidates/{k}", radius=MARKER_RADIUS_M * 0.6,
                                                    color=COLOURS["candidate"], visible=False, position=tuple(candidate))
                marker.on_click(lambda event, k=k: self._candidate_click(view, k, event))
                view.candidate_nodes.append(marker)
            client.camera.up_direction = (0.0, 0.0, 1.0)
            client.camera.position = tuple(view.eye)
            client.camera.look_at = tuple(float(value) for value in look_at)
        client.flush()

    def _draw_cloud(self, view: View) -> None:
        """The cloud as CLOUD_COLOURS single-colour clouds (``wire_points``, ``colour_groups``),
        in the colours the overlay asks for; replaces the one drawn before."""
        client, root = view.client, f"/sample/{view.sample_id}/cloud"
        if "cloud" in view.nodes:
            view.nodes.pop("cloud").remove()
        scene = view.scene
        points = scene.points
        view.nodes["cloud"] = client.scene.add_frame(root, show_axes=False, position=tuple(scene.offset))
        nocs = view.overlay.colour == "nocs" and view.nocs is not None
        palette, groups = scene.colours("nocs" if nocs else "rgb")
        for g, colour in enumerate(palette):
            members = points[groups == g]
            if len(members):
                client.scene.add_point_cloud(f"{root}/{g}", points=members, colors=tuple(int(c) for c in colour),
                                             point_size=0.005, point_shape="circle", precision="float16")

    def _draw_overlay(self, view: View) -> None:
        client = view.client
        if client is None or view.sample_id is None:
            return
        root = f"/sample/{view.sample_id}/overlay"
        scene = client.scene
        with client.atomic():
            if "overlay" in view.nodes:
                view.nodes.pop("overlay").remove()
            view.nodes["overlay"] = scene.add_frame(root, show_axes=False)
            for i, point in enumerate(view.points):
                label = view.overlay.labels[i] if i < len(view.overlay.labels) else ""
                scene.add_icosphere(f"{root}/point{i}", radius=MARKER_RADIUS_M, color=COLOURS["pick"],
                                    position=tuple(view.on_top(np.asarray(point))))
                scene.add_label(f"{root}/point{i}/label", f"{i + 1} {label}".strip(), position=(0.0, 0.0, 0.02))
            for pair in view.overlay.pairs:
                ends = view.on_top(np.asarray(pair.xyz))  # (2, 3)
                colour = COLOURS[pair.name]
                scene.add_line_segments(f"{root}/pair{pair.name}", ends[None], colour,
                                        thickness=8.0, thickness_units="screen")
                for side, end in zip(("L", "R"), ends):
                    scene.add_icosphere(f"{root}/pair{pair.name}/{side}", radius=MARKER_RADIUS_M, color=colour,
                                        position=tuple(end))
                    scene.add_label(f"{root}/pair{pair.name}/{side}/label", f"{pair.name} {side}",
                                    position=LABEL_OFFSETS[pair.name])
            for marker in view.candidate_nodes:
                marker.visible = view.overlay.show_candidates
        client.flush()


def lease_holder(db: Database) -> Callable[[int, int], bool]:
    """``Viewer``'s ``lease_held`` for a store: whether a user holds a live, unexpired lease on a sample."""

    def held(user_id: int, sample_id: int) -> bool:
        with db.session() as session:
            return session.scalar(select(Lease.id).where(
                Lease.user_id == user_id, Lease.sample_id == sample_id, Lease.status == LeaseStatus.live,
                Lease.expires_at > utcnow()).limit(1)) is not None

    return held


def nocs_loader(db: Database, blobs: BlobStore) -> Callable[[int, np.ndarray], np.ndarray | None]:
    """``Viewer``'s ``nocs_of`` for a store: the predicted NOCS the worker kept with a sample
    (``policy.keys.PREDICTION_ARRAYS``) spread over its whole cloud, or None when it kept none."""

    def nocs_of(sample_id: int, xyz: np.ndarray) -> np.ndarray | None:
        with db.session() as session:
            row = session.get(Sample, sample_id)
        if row is None or not {PRED_NOCS, PRED_INDEX} <= set(row.blobs):
            return None
        arrays = load_arrays(blobs, row, [PRED_NOCS, PRED_INDEX])
        return spread_nocs(xyz, arrays[PRED_INDEX].astype(np.int64), arrays[PRED_NOCS])

    return nocs_of


def start_viewer(app: Any, host: str, port: int) -> Viewer:
    """Start the viser server beside the web app and register it as the app's 3D view."""
    import viser

    server = viser.ViserServer(host=host, port=port, label="FoldLoop", verbose=False)
    from app.security import cookie_session_user

    db, blobs = app.extensions["foldloop.store"]
    viewer = Viewer(server, app.config["SECRET_KEY"], session_user=cookie_session_user(app),
                    lease_held=lease_holder(db), nocs_of=nocs_loader(db, blobs))
    app.extensions["foldloop.viewer"] = viewer
    log.info("3D view (viser) on %s:%d", host, viewer.port)
    return viewer
