"""The annotation page and its 3D view's binding, without a browser."""

import itertools
import json
import re
import threading
import time

import numpy as np
import pytest
from factories import PASSWORD, make_samples
from sqlalchemy import select

from app import create_app
from app.annotate import ACTION_KEYS, nocs_words
from app.viewer import (BUSY_RETRY_MS, MARKER_RADIUS_M, SNAP_RADIUS_M, VIEW_FOV_RAD, Overlay, OverlayPair, View, Viewer,
                        colour_groups, framing,
                        handshake_request, lease_holder, nearest_point, nocs_colours, nocs_loader, spread_nocs,
                        wire_error, wire_points)
from policy.keys import PRED_INDEX, PRED_NOCS
from store.enums import AnnotationAction, LeaseStatus
from store.models import Lease, Sample
from store.errors import Forbidden
from store.leasing import lease_next_sample, release_lease, submit_annotation
from store.payloads import POINT_COUNTS
from store.samples import SampleFields, load_arrays, log_sample


@pytest.fixture(scope="module")
def viser_server():
    import viser

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield server
    server.stop()


def page_config(html: bytes) -> dict:
    match = re.search(rb'<script type="application/json" id="annotate-config">(.*?)</script>', html, re.S)
    return json.loads(match.group(1))


def test_viser_keeps_each_clients_handshake_where_the_viewer_reads_it(viser_server):
    """The contract with viser's private state (app.viewer.handshake_request): a client's
    websocket path and headers, by client id, while it is connected; None once it has gone."""
    import msgspec
    import viser
    from viser._messages import ViewerCameraMessage
    from websockets.sync.client import connect

    seen = []

    @viser_server.on_client_connect
    def _record(client):
        request = handshake_request(viser_server, client.client_id)
        seen.append((client.client_id, request.path, request.headers.get("Cookie")))

    # viser counts a client as connected at its first camera message, as the browser sends it
    camera = ViewerCameraMessage(wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.0, 0.0, 1.0), fov=1.3, near=0.01, far=100.0,
                                 image_height=480, image_width=640, look_at=(0.0, 0.0, 0.0), up_direction=(0.0, 0.0, 1.0))
    with connect(f"ws://127.0.0.1:{viser_server.get_port()}/?bind=abc", additional_headers={"Cookie": "session=s1"},
                 subprotocols=[f"viser-v{viser.__version__}"]) as websocket:
        websocket.send(msgspec.msgpack.encode(camera.as_serializable_dict()))
        deadline = time.monotonic() + 10
        while not seen and time.monotonic() < deadline:
            time.sleep(0.02)
    assert [(path, cookie) for _, path, cookie in seen] == [("/?bind=abc", "session=s1")]
    deadline = time.monotonic() + 10
    while handshake_request(viser_server, seen[0][0]) is not None and time.monotonic() < deadline:
        time.sleep(0.02)
    assert handshake_request(viser_server, seen[0][0]) is None


def test_annotators_get_the_page_and_operators_do_not(client, auth, accounts):
    auth.login("operator")
    assert client.get("/annotate/").status_code == 403
    auth.logout()
    auth.login("annotator0")
    response = client.get("/annotate/")
    assert response.status_code == 200
    config = page_config(response.data)
    assert config["view"] is None and config["urls"]["lease"] == "/api/lease"
    assert b"No 3D view runs in this web process" in response.data


def test_the_page_offers_every_answer_with_its_key_and_point_names(client, auth, accounts):
    """The page copies no action keys, labels or point counts: they come in its config."""
    auth.login("annotator0")
    actions = page_config(client.get("/annotate/").data)["actions"]
    assert [a["value"] for a in actions] == [action.value for action in ACTION_KEYS]
    assert {a["value"] for a in actions} == {action.value for action in AnnotationAction}
    assert len({a["key"] for a in actions}) == len(actions)
    assert {a["value"]: len(a["points"]) for a in actions} == {a.value: n for a, n in POINT_COUNTS.items()}
    assert next(a for a in actions if a["value"] == "pick_and_place") == {
        "value": "pick_and_place", "key": "p", "label": "pick and place",
        "points": ["left pick", "right pick", "left place", "right place"], "targets": [2, 3]}


def test_the_page_drives_the_api_with_its_session_and_csrf_token(db, tmp_path, accounts, viser_server):
    app = create_app({"TESTING": True, "DATABASE_URL": db.url, "BLOB_DIR": str(tmp_path / "blobs"),
                      "SECRET_KEY": "csrf-secret"})
    viewer = Viewer(viser_server, "csrf-secret")
    app.extensions["foldloop.viewer"] = viewer
    make_samples(db, app.extensions["foldloop.store"][1], 1, points=2000)
    client = app.test_client()
    login_page = client.get("/auth/login").data.decode()
    csrf = re.search(r'name="csrf_token" type="hidden" value="([^"]+)"', login_page).group(1)
    client.post("/auth/login", data={"username": "annotator0", "password": PASSWORD, "csrf_token": csrf})
    html = client.get("/annotate/").data
    config = page_config(html)
    token = re.search(rb'<meta name="csrf-token" content="([^"]+)"', html).group(1).decode()
    # the iframe goes to viser on the page's host, carrying a bind token for this user's view
    src = re.search(rb'<iframe id="viewer" src="([^"]+)"', html).group(1).decode().replace("&amp;", "&")
    assert src.startswith(f"http://localhost:{viewer.port}/?websocket=ws%3A%2F%2Flocalhost%3A{viewer.port}")
    bind = re.search(r"bind%3D([^&]+)", src).group(1)
    assert viewer.view_for_token(bind).id == config["view"]

    assert client.post("/api/lease", json={"view": config["view"]}).status_code == 400  # no CSRF header
    response = client.post("/api/lease", json={"view": config["view"]}, headers={"X-CSRFToken": token})
    assert response.status_code == 200
    grant = response.get_json()["lease"]
    assert viewer.state(config["view"], accounts.annotators[0].id)["sample_id"] == grant["sample_id"]
    overlay = {"points": [], "capacity": 2, "labels": ["left grasp", "right grasp"]}
    response = client.post(config["urls"]["view"], json={"token": grant["token"], "overlay": overlay},
                           headers={"X-CSRFToken": token})
    assert response.status_code == 200 and response.get_json()["points"] == []

    # the page's beacon as it closes: no headers, so the CSRF token travels in the form
    release = config["urls"]["release"]
    assert client.post(release, data={"token": grant["token"]}).status_code == 400  # no CSRF token
    assert client.post(release, data={"csrf_token": token}).status_code == 422  # no lease token
    response = client.post(release, data={"csrf_token": token, "token": grant["token"]})
    assert response.status_code == 200 and response.get_json() == {"sample_id": grant["sample_id"]}
    with db.session() as session:
        assert session.scalars(select(Lease.status).where(Lease.sample_id == grant["sample_id"])).one() == LeaseStatus.released
    assert client.post(release, data={"csrf_token": token, "token": grant["token"]}).status_code == 409


def test_bind_tokens_are_signed_expire_and_name_a_live_view(viser_server):
    viewer = Viewer(viser_server, "secret-a")
    view_id, token = viewer.open_view(user_id=1)
    assert viewer.view_for_token(token).id == view_id
    with pytest.raises(Forbidden, match="not genuine"):
        Viewer(viser_server, "secret-b").view_for_token(token)
    with pytest.raises(Forbidden, match="not genuine"):
        viewer.view_for_token(token[:-2] + "xx")
    time.sleep(1.1)
    with pytest.raises(Forbidden, match="expired"):
        Viewer(viser_server, "secret-a", bind_seconds=0).view_for_token(token)
    # a user's oldest views close when they open more (old tabs), and their tokens die with them
    for _ in range(4):
        viewer.open_view(user_id=1)
    with pytest.raises(Forbidden, match="closed"):
        viewer.view_for_token(token)


def test_a_view_refuses_everyone_but_its_owner(viser_server):
    viewer = Viewer(viser_server, "secret")
    view_id, _ = viewer.open_view(user_id=1)
    with pytest.raises(Forbidden):
        viewer.state(view_id, user_id=2)
    with pytest.raises(Forbidden):
        viewer.show(view_id, 2, 5, np.zeros((3, 3), np.float32), np.zeros((3, 3), np.uint8), np.zeros((0, 3)))


def test_a_click_ray_picks_the_visible_point_nearest_it():
    grid = np.stack(np.meshgrid(np.linspace(-0.3, 0.3, 61), np.linspace(-0.3, 0.3, 61)), -1).reshape(-1, 2)
    top = np.column_stack([grid, np.full(len(grid), 0.05)])
    under = np.column_stack([grid, np.zeros(len(grid))])
    xyz = np.concatenate([under, top]).astype(np.float32)  # (2N, 3): a folded layer over another
    origin = np.array([0.0, -0.2, 1.0])
    target = np.array([0.101, 0.099, 0.05])
    index = nearest_point(xyz, origin, target - origin)
    assert np.allclose(xyz[index], [0.1, 0.1, 0.05])
    with pytest.raises(ValueError):
        nearest_point(np.zeros((0, 3)), origin, target)


def test_a_marker_click_and_its_scene_echo_add_one_point():
    view = View(id="v", user_id=1, overlay=Overlay(capacity=2))
    ray = (0.0, 0.0, 1.0, 0.0, 0.0, -1.0)
    assert view.click(ray, (0.01, 0.0, 0.0), snapped=False)  # the scene's report
    assert view.click(ray, (0.0, 0.0, 0.0), snapped=True)  # the marker's report of the same click
    assert view.points == [(0.0, 0.0, 0.0)]
    assert not view.click(ray, (0.01, 0.0, 0.0), snapped=False)  # the scene's echo after the marker
    assert view.points == [(0.0, 0.0, 0.0)]
    other = (0.1, 0.0, 1.0, 0.0, 0.0, -1.0)
    assert view.click(other, (0.1, 0.0, 0.0), snapped=False)
    assert not view.click((0.2, 0.0, 1.0, 0.0, 0.0, -1.0), (0.2, 0.0, 0.0), snapped=False)  # capacity reached
    assert view.points == [(0.0, 0.0, 0.0), (0.1, 0.0, 0.0)]


def _lease_and_fetch(client) -> tuple[dict, dict]:
    grant = client.post("/api/lease", json={}).get_json()["lease"]
    sample = client.get("/api/sample?arrays=", headers={"X-Lease-Token": grant["token"]}).get_json()
    return grant, sample


def test_the_model_points_offered_are_points_the_server_accepts(client, auth, accounts, db, app_blobs):
    """The "a" key once offered fold1 points below the table, refused only at submit: now every
    offered suggestion passes the submit's own checks, and a withheld one says why."""
    [row] = make_samples(db, app_blobs, 1, points=2000)
    with db.transaction() as session:
        sample = session.get(Sample, row.id)
        prediction = dict(sample.prediction)
        place = [list(point) for point in prediction["fold1_place"]]
        place[0][2] -= 0.08  # the left place point 8 cm below the cloth
        sample.prediction = {**prediction, "fold1_place": place}
    auth.login("annotator0")
    grant, offered = _lease_and_fetch(client)
    assert "fold1" not in offered["suggested_points"]
    assert "left place" in offered["withheld_points"]["fold1"] and "from the garment's cloud" in offered["withheld_points"]["fold1"]
    assert {"fling", "drag", "pick_and_place", "fold2"} <= set(offered["suggested_points"])
    for action, points in offered["suggested_points"].items():
        assert len(points) == POINT_COUNTS[AnnotationAction(action)], action
    answer = {"action": "drag", "action_points": offered["suggested_points"]["drag"]}
    response = client.post("/api/submit", json={"token": grant["token"], "idempotency_key": "k", "annotation": answer})
    assert response.status_code == 200, response.get_json()


def test_best_vs_all_is_not_asked_for_the_models_own_pair_and_no_comparison_says_why(client, auth, accounts, db, app_blobs):
    """An untrained model's candidates lie within centimetres of each other: every pair is
    unsafe, so no comparison can be offered; the sample says why instead of showing nothing."""
    [trained, untrained] = make_samples(db, app_blobs, 2, points=2000)
    with db.transaction() as session:
        row = session.get(Sample, untrained.id)
        xyz = np.asarray(row.prediction["candidates_xyz"])
        huddled = (xyz[0] + 0.01 * np.arange(len(xyz))[:, None] * np.array([1.0, 0.0, 0.0])).tolist()
        row.prediction = {**row.prediction, "candidates_xyz": huddled}
    auth.login("annotator0")
    grant, sample = _lease_and_fetch(client)  # newest first: the untrained one
    assert sample["sample_id"] == untrained.id and sample["comparisons"] == []
    assert "none of the 28 pairs of the model's 8 candidates can be flung" in sample["comparisons_note"]
    client.post("/api/skip", json={"token": grant["token"], "reason": "cant_judge"})
    grant, sample = _lease_and_fetch(client)
    assert sample["sample_id"] == trained.id and len(sample["comparisons"]) == 16 and sample["comparisons_note"] is None
    own = sample["suggested_points"]["fling"]  # the model's best pair
    verdict = client.post("/api/check", json={"token": grant["token"], "action": "fling", "points": own}).get_json()
    assert verdict["refusal"] is None and "the model's own pair" in verdict["best_vs_all_unasked"]
    beside = [[x + 0.003, y, z] for x, y, z in own]  # on the cloth, 3 mm from the candidates: the annotator's own
    verdict = client.post("/api/check", json={"token": grant["token"], "action": "fling", "points": beside}).get_json()
    assert verdict == {"refusal": None, "best_vs_all_unasked": None}
    verdict = client.post("/api/check", json={"token": grant["token"], "action": "fold1", "points": own}).get_json()
    assert "fold1 needs 4 action points" in verdict["refusal"]


def test_the_view_says_why_a_clicked_point_would_be_refused():
    cloud = np.zeros((10, 3), np.float32)
    cloud[:, 0] = np.linspace(0, 0.5, 10)
    view = View(id="v", user_id=1, xyz=cloud, overlay=Overlay(capacity=2))
    view.points = [(0.1, 0.0, 0.0), (0.2, 0.3, 0.0)]
    assert view.state()["problems"] == [None, "0.30 m from the garment's cloud (at most 0.05 m)"]


def test_a_place_target_may_lie_on_the_bare_table_and_a_pick_may_not(client, auth, accounts, db, app_blobs):
    [row] = make_samples(db, app_blobs, 1, points=2000)
    auth.login("annotator0")
    grant, sample = _lease_and_fetch(client)
    picks = [list(p) for p in row.prediction["fold1_pick"]]  # on the cloth
    table = [[0.75, 0.0, 0.0], [0.8, 0.1, 0.0]]  # on the table, 20+ cm beyond the sleeves
    check = lambda points: client.post("/api/check", json={"token": grant["token"], "action": "fold1",  # noqa: E731
                                                         "points": points}).get_json()["refusal"]
    assert check([*picks, *table]) is None
    assert "left pick is 0." in check([table[0], picks[1], *table])
    floating = [[0.75, 0.0, 0.1], table[1]]  # 10 cm above the table: neither on it nor on the cloth
    assert "left place is" in check([*picks, *floating])
    released = [[0.75, 0.0, 0.02], [0.8, 0.1, 0.02]]  # where a rig's grippers open, as the scripted expert answers
    assert check([*picks, *released]) is None
    answer = {"action": "fold1", "action_points": [*picks, *table]}
    response = client.post("/api/submit", json={"token": grant["token"], "idempotency_key": "t", "annotation": answer})
    assert response.status_code == 200, response.get_json()


def test_a_click_for_a_place_target_lands_where_the_ray_meets_the_table():
    cloud = np.array([[0.0, 0.0, 0.01], [0.1, 0.0, 0.01]], np.float32)
    view = View(id="v", user_id=1, xyz=cloud, overlay=Overlay(capacity=4, table_targets=[2, 3]))
    origin, direction = np.array([0.0, 0.0, 1.0]), np.array([0.5, 0.0, -1.0])
    assert view.target_point(0, origin, np.array([0.1, 0.0, -1.0])) == pytest.approx((0.1, 0.0, 0.01))  # a pick snaps to the cloth
    assert view.target_point(2, origin, direction) == pytest.approx((0.5, 0.0, 0.0))  # a place meets z = 0
    assert "does not meet the table" in view.target_point(2, origin, np.array([0.0, 0.0, 1.0]))  # never meets it


def test_a_click_off_the_cloth_snaps_only_within_the_snap_radius_and_the_page_hears_why():
    """A click on the bare table for a point that must be on the cloth is not moved onto the
    cloth far away: it is refused, the view's state says why, and the next good click clears it."""
    cloud = np.array([[0.0, 0.0, 0.01], [0.1, 0.0, 0.01]], np.float32)
    view = View(id="v", user_id=1, xyz=cloud, overlay=Overlay(capacity=4, table_targets=[2, 3]))
    origin = np.array([0.0, 0.0, 1.0])
    near = (0.1 + SNAP_RADIUS_M / 2, 0.0, 0.01)  # half the radius beside the cloth point: snaps to it
    assert view.target_point(0, origin, np.array(near) - origin) == pytest.approx((0.1, 0.0, 0.01))
    far = view.target_point(0, origin, np.array([0.45, 0.0, 0.0]) - origin)  # 35 cm beyond the cloth
    assert isinstance(far, str) and "cm off the cloth" in far
    version = view.version
    view.refuse_click(far)
    assert view.version > version and view.state()["click_refusal"] == far and view.points == []
    assert view.click((0.0, 0.0, 1.0, 0.1, 0.0, -1.0), (0.1, 0.0, 0.01), snapped=False)
    assert view.state()["click_refusal"] is None


@pytest.mark.parametrize("tail", [(0.0, -1.0), (1.0, 0.0), (-0.8, 0.6)])
def test_the_camera_frames_the_clouds_bounds_not_its_mean(tail):
    """A lopsided cloud (most points in a shirt, a thin strip flung far out) is in view whole:
    every corner of its bounds lies inside the vertical field of view, seen from the eye."""
    from factories import tshirt_cloud

    body, _ = tshirt_cloud(np.random.default_rng(0), 4500)
    along = np.linspace(0.3, 1.2, 500)[:, None]
    strip = np.column_stack([along * tail[0], along * tail[1], np.full(500, 0.005)])
    xyz = np.concatenate([body, strip]).astype(np.float32)
    eye, look_at = framing(xyz)
    assert np.allclose(look_at[:2], (xyz.min(axis=0)[:2] + xyz.max(axis=0)[:2]) / 2)
    low, high = xyz.min(axis=0), xyz.max(axis=0)
    for corner in itertools.product(*zip(low, high)):
        offset = np.asarray(corner) - eye
        # the camera looks (nearly) straight down: the angle off its axis, per screen axis
        for axis in (0, 1):
            assert abs(offset[axis]) / -offset[2] < np.tan(VIEW_FOV_RAD / 2), corner


@pytest.mark.parametrize(("nocs", "words"), [
    ((0.75, 0.9, 1.0), "left shoulder"), ((0.2, 0.1, 1.0), "right hem"), ((0.95, 0.8, 0.0), "left sleeve"),
    ((0.02, 0.8, 1.0), "right sleeve"), ((0.5, 0.95, 1.0), "collar"), ((0.3, 0.5, 1.0), "right side"),
])
def test_a_candidate_is_named_by_where_it_lies_on_the_garment(nocs, words):
    assert nocs_words(nocs) == words


def test_the_sample_names_each_candidate_in_words(client, auth, accounts, db, app_blobs):
    [row] = make_samples(db, app_blobs, 1, points=2000)
    auth.login("annotator0")
    _, sample = _lease_and_fetch(client)
    assert sample["candidate_words"] == [nocs_words(nocs) for nocs in row.prediction["candidates_nocs"]]
    assert len(sample["candidate_words"]) == 8


# --- the 3D view on the wire: a cloud, a click pushed to the page, a lease that ends -------------


@pytest.fixture
def fresh_viser():
    """A viser server of the test's own, so no other test's Viewer answers its clients."""
    import viser

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield server
    server.stop()


class BoundClient:
    """A viser client as the page's iframe is: bound to a view by its token; counts what it receives."""

    def __init__(self, viewer: Viewer, token: str) -> None:
        import msgspec
        import viser
        from viser._messages import ViewerCameraMessage
        from websockets.sync.client import connect

        self.websocket = connect(f"ws://127.0.0.1:{viewer.port}/?bind={token}",
                                 subprotocols=[f"viser-v{viser.__version__}"], max_size=None)
        # viser counts a client as connected at its first camera message, as the browser sends it
        camera = ViewerCameraMessage(wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.0, 0.0, 1.0), fov=1.3, near=0.01,
                                     far=100.0, image_height=480, image_width=640, look_at=(0.0, 0.0, 0.0),
                                     up_direction=(0.0, 0.0, 1.0))
        self.websocket.send(msgspec.msgpack.encode(camera.as_serializable_dict()))

    def received(self, quiet_s: float = 1.0) -> list[bytes]:
        """Every frame until none came for ``quiet_s`` seconds."""
        frames = []
        while True:
            try:
                frames.append(self.websocket.recv(timeout=quiet_s))
            except TimeoutError:
                return frames

    def close(self) -> None:
        self.websocket.close()


def _size(frames: list[bytes]) -> int:
    return sum(len(frame) for frame in frames)


def _messages(frames: list[bytes]) -> bytes:
    """The msgpack part of viser's frames, decompressed (viser 1.1.1's wire format: the
    sizes of the msgpack part, then it zstd-compressed, then the raw arrays)."""
    import zstandard

    return b"".join(zstandard.ZstdDecompressor().decompress(frame[16:16 + int.from_bytes(frame[8:16], "little")],
                                                            max_output_size=int.from_bytes(frame[:8], "little"))
                    for frame in frames)


def _until(condition, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


def _shirt(points: int, shift: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    from factories import tshirt_cloud

    xyz, rgb = tshirt_cloud(np.random.default_rng(0), points)
    return xyz + np.float32([shift, 0.0, 0.0]), rgb


def test_a_cloud_of_20k_points_is_under_150_kb_on_the_wire(fresh_viser):
    viewer = Viewer(fresh_viser, "secret")
    view_id, token = viewer.open_view(user_id=1)
    client = BoundClient(viewer, token)
    try:
        _until(lambda: viewer.state(view_id, 1)["connected"])
        client.received(quiet_s=0.5)  # the empty scene of a new client
        xyz, rgb = _shirt(20_000)
        viewer.show(view_id, 1, 7, xyz, rgb, np.zeros((8, 3), np.float32))
        sent = _size(client.received())
    finally:
        client.close()
    assert 6 * 20_000 < sent < 150_000, sent  # 6 bytes a point: float16 positions, colours by group


def test_a_point_on_the_wire_lies_within_its_stated_error_and_a_click_on_it_maps_back():
    """wire_points keeps every point within wire_error (a fraction of a millimetre for a
    garment), wherever on the table the garment lies; a click ray through a dot as the browser
    draws it picks a stored point within a dot's size (5 mm) of that line of sight."""
    xyz, _ = _shirt(20_000, shift=3.0)  # 3 m off the origin: world-frame float16 would be 1 mm off
    centre, wire = wire_points(xyz)
    drawn = wire.astype(np.float64) + centre  # (N, 3) what the browser draws
    assert wire.dtype == np.float16
    assert np.abs(drawn - xyz).max() <= wire_error(xyz) < 0.0005
    eye = np.array([3.0, -0.02, 0.5])
    for aimed in drawn[:: 997]:
        direction = aimed - eye
        picked = xyz[nearest_point(xyz, eye, direction)].astype(np.float64)
        offset = picked - eye
        across = np.linalg.norm(offset - (offset @ direction) / (direction @ direction) * direction)
        assert across < 0.005


def test_a_clouds_colours_are_reduced_to_groups_close_to_them():
    _, rgb = _shirt(20_000)
    palette, groups = colour_groups(rgb)
    assert len(palette) <= 16 and groups.shape == (20_000,)
    error = np.abs(palette[groups].astype(int) - rgb.astype(int)).max(axis=1)
    assert np.median(error) <= 8  # of 255: the shading a person sees is kept


def test_a_click_reaches_the_waiting_page_at_once(fresh_viser, monkeypatch):
    """The long poll answers when the click lands, not at its next check of the lease."""
    import app.viewer as viewer_module

    monkeypatch.setattr(viewer_module, "LEASE_CHECK_S", 60.0)
    viewer = Viewer(fresh_viser, "secret")
    view_id, _ = viewer.open_view(user_id=1)
    xyz, rgb = _shirt(2000)
    viewer.show(view_id, 1, 7, xyz, rgb, np.zeros((0, 3), np.float32))
    viewer.set_overlay(view_id, 1, Overlay(capacity=2))
    view = viewer._own(view_id, 1)
    before = viewer.state(view_id, 1)["version"]
    answers = []
    waiter = threading.Thread(target=lambda: answers.append(viewer.wait_state(view_id, 1, before, timeout=30)))
    start = time.monotonic()
    waiter.start()
    time.sleep(0.2)  # let it wait (were the click first, it would answer at once all the same)
    with view.lock:
        view.click((0.0, 0.0, 1.0, 0.0, 0.0, -1.0), tuple(map(float, xyz[0])), snapped=False)
    waiter.join(timeout=30)
    assert answers and answers[0]["points"] == [list(map(float, xyz[0]))]
    assert time.monotonic() - start < 10  # not the 30 s timeout


def test_at_most_max_waiting_requests_wait_and_the_others_are_told_when_to_ask_again(fresh_viser):
    viewer = Viewer(fresh_viser, "secret", max_waiting=1)
    view_id, _ = viewer.open_view(user_id=1)
    other_view, _ = viewer.open_view(user_id=2)
    version = viewer.state(view_id, 1)["version"]
    first = threading.Thread(target=lambda: viewer.wait_state(view_id, 1, version, timeout=30))
    first.start()
    turned_away = []
    _until(lambda: turned_away.append(viewer.wait_state(other_view, 2, version, timeout=0.05)) or
           "retry_ms" in turned_away[-1])
    assert turned_away[-1]["retry_ms"] == BUSY_RETRY_MS
    view = viewer._own(view_id, 1)
    with view.lock:
        view.bump()  # the first waiter answers
    first.join(timeout=30)
    assert not first.is_alive()


def _waiting(viewer: Viewer, view_id: str, user: int, answers: list) -> threading.Thread:
    version = viewer.state(view_id, user)["version"]
    thread = threading.Thread(target=lambda: answers.append(viewer.wait_state(view_id, user, version, timeout=30)))
    thread.start()
    _until(lambda: any(wait.view.id == view_id for wait in viewer._waits.get(user, [])) or answers)
    return thread


def test_one_annotator_holds_one_waiting_slot_and_the_others_keep_theirs(fresh_viser):
    """Issue 29 item 5. Before: one annotator's pages took every slot (4 views, 4 waits), and
    every other annotator's page was answered at once and fell back to polling each second."""
    viewer = Viewer(fresh_viser, "secret", max_waiting=4)
    hog = [viewer.open_view(user_id=1)[0] for _ in range(4)]
    answers: list = []
    first = _waiting(viewer, hog[-1], 1, answers)  # the latest view holds the annotator's slot
    for view_id in hog[:-1]:  # earlier views are told to poll
        assert viewer.wait_state(view_id, 1, viewer.state(view_id, 1)["version"], timeout=5)["retry_ms"] == BUSY_RETRY_MS
    other, _ = viewer.open_view(user_id=2)
    theirs: list = []
    second = _waiting(viewer, other, 2, theirs)
    assert not theirs  # waiting, not turned away
    for view_id, user, thread in ((hog[-1], 1, first), (other, 2, second)):
        view = viewer._own(view_id, user)
        with view.lock:
            view.bump()
        thread.join(timeout=10)
    assert "retry_ms" not in answers[0] and "retry_ms" not in theirs[0]


def test_a_reloaded_page_takes_the_slot_of_its_old_request(fresh_viser):
    """A reloaded page opens a new view while the old page's request still waits on the server
    (the browser closed its connection; the server cannot tell): the new view's request takes
    the slot and the old one answers at once, instead of the new page polling for 20 s."""
    viewer = Viewer(fresh_viser, "secret")
    old, _ = viewer.open_view(user_id=1)
    answers: list = []
    stale = _waiting(viewer, old, 1, answers)
    new, _ = viewer.open_view(user_id=1)
    fresh: list = []
    current = _waiting(viewer, new, 1, fresh)
    stale.join(timeout=5)
    assert not stale.is_alive() and answers[0]["retry_ms"] == BUSY_RETRY_MS
    assert not fresh and [wait.view.id for wait in viewer._waits[1]] == [new]
    view = viewer._own(new, 1)
    with view.lock:
        view.bump()
    current.join(timeout=10)
    assert "retry_ms" not in fresh[0] and viewer._waits == {}


@pytest.mark.parametrize("ending", ["released", "submitted", "expired"])
def test_the_view_stops_showing_a_sample_when_its_lease_ends(db, app_blobs, accounts, fresh_viser, ending):
    make_samples(db, app_blobs, 1, points=2000)
    viewer = Viewer(fresh_viser, "secret", lease_held=lease_holder(db))
    user = accounts.annotators[0].id
    grant = lease_next_sample(db, user, lease_seconds=2 if ending == "expired" else 600)
    view_id, token = viewer.open_view(user_id=user)
    client = BoundClient(viewer, token)
    try:
        _until(lambda: viewer.state(view_id, user)["connected"])
        xyz, rgb = _shirt(20_000)
        viewer.show(view_id, user, grant.sample_id, xyz, rgb, np.zeros((0, 3), np.float32))
        version = viewer.state(view_id, user)["version"]
        assert viewer.wait_state(view_id, user, version - 1)["sample_id"] == grant.sample_id  # still leased
        client.received(quiet_s=0.5)
        if ending == "released":
            release_lease(db, grant.token, user)
        elif ending == "submitted":
            submit_annotation(db, app_blobs, grant.token, user, {"action": "done"}, "key-1")
        state = viewer.wait_state(view_id, user, version, timeout=30)
        assert state["sample_id"] is None and state["points"] == []
        assert b"the lease on this sample ended" in _messages(client.received(quiet_s=0.5))
    finally:
        client.close()
    # a client that connects now (the iframe reloaded) gets no cloud
    late = BoundClient(viewer, token)
    try:
        assert _size(late.received()) < 20_000  # the 20k-point cloud alone is 120 kB
    finally:
        late.close()


def test_every_point_takes_the_predicted_nocs_of_the_points_the_model_saw_near_it():
    xyz = np.array([[0.0, 0.0, 0.0], [0.005, 0.005, 0.0], [0.5, 0.5, 0.0], [0.011, 0.0, 0.0]], np.float32)
    nocs = spread_nocs(xyz, np.array([0, 3]), np.array([[0.2, 0.4, 0.6], [0.4, 0.6, 0.8]], np.float32))
    assert nocs[0] == pytest.approx([0.2, 0.4, 0.6]) and nocs[3] == pytest.approx([0.4, 0.6, 0.8])  # seen: their own
    assert nocs[1] == pytest.approx([0.3, 0.5, 0.7])  # unseen, in their 2 cm cell: its mean
    assert np.isnan(nocs[2]).all()  # nothing seen near it: grey on screen
    assert nocs_colours(nocs).tolist() == [[51, 102, 153], [76, 128, 179], [150, 150, 150], [102, 153, 204]]


def test_the_cloud_is_coloured_by_predicted_nocs_on_request_or_the_view_says_why_not(db, app_blobs, fresh_viser):
    """With a sample the worker logged with its predicted NOCS (as robot_worker.decide does),
    asking for NOCS colours redraws the cloud in them; a sample without says so."""
    [plain] = make_samples(db, app_blobs, 1, points=2000)
    xyz = load_arrays(app_blobs, plain, ["xyz"])["xyz"]
    index = np.arange(0, len(xyz), 5, dtype=np.int32)
    predicted = np.clip(xyz[index] + 0.5, 0, 1).astype(np.float32)  # (M, 3) some NOCS of the seen points
    arrays = {name: load_arrays(app_blobs, plain, [name])[name] for name in plain.blobs}
    fields = SampleFields(camera=plain.camera, prediction=plain.prediction, action_type=plain.action_type,
                          action_points=plain.action_points)
    kept = log_sample(db, app_blobs, plain.episode_id, 1, {**arrays, PRED_NOCS: predicted, PRED_INDEX: index}, fields)
    viewer = Viewer(fresh_viser, "secret", nocs_of=nocs_loader(db, app_blobs))
    view_id, token = viewer.open_view(user_id=1)
    client = BoundClient(viewer, token)
    try:
        _until(lambda: viewer.state(view_id, 1)["connected"])
        for row, colour, note in ((kept, "nocs", None), (plain, "rgb", "no predicted NOCS")):
            viewer.show(view_id, 1, row.id, xyz, load_arrays(app_blobs, row, ["rgb"])["rgb"], np.zeros((0, 3)))
            client.received(quiet_s=0.5)
            state = viewer.set_overlay(view_id, 1, Overlay(colour="nocs"))
            assert state["colour"] == colour and (note or "") in (state["colour_note"] or "")
            viewer.wait_drawn()  # drawn after set_overlay answered
            redrawn = _size(client.received(quiet_s=0.5))
            assert redrawn > 6 * len(xyz)  # the cloud again, in the colours asked for
        assert viewer.set_overlay(view_id, 1, Overlay())["colour_note"] is None
    finally:
        client.close()


def _sheet_with_a_heap() -> tuple[np.ndarray, np.ndarray]:
    """A 40 cm sheet on the table whose left half has cloth heaped 8 cm high over it (N, 3), and a
    fling pair (2, 3): one end on the lower layer under the heap, the other on the open right half."""
    grid = np.stack(np.meshgrid(np.linspace(0, 0.4, 81), np.linspace(0, 0.4, 81)), axis=-1).reshape(-1, 2)
    lower = np.c_[grid, np.full(len(grid), 0.004)]
    heap = grid[grid[:, 0] < 0.2]
    xyz = np.concatenate([lower, np.c_[heap, np.full(len(heap), 0.08)]]).astype(np.float32)
    return xyz, np.float32([[0.1, 0.2, 0.004], [0.3, 0.2, 0.004]])


def _hidden_by(xyz: np.ndarray, eye: np.ndarray, target: np.ndarray, radius: float) -> int:
    """How many cloud points (N, 3) lie between the camera at ``eye`` and ``target`` within ``radius`` of the sight line."""
    sight = target - eye
    along = (xyz - eye) @ sight / (sight @ sight)  # (N,) 0 at the eye, 1 at the target
    across = np.linalg.norm(xyz - eye - along[:, None] * sight, axis=1)  # (N,)
    return int(((along > 0) & (along < 1) & (across < radius)).sum())


def test_a_pairs_markers_and_line_stay_in_sight_when_its_point_lies_under_a_fold(fresh_viser):
    """The scene's pair nodes as the client gets them: each end on the pixel of its point (on the
    camera's line of sight through it), and no cloud point between the camera and any part of
    the pair's line, though one end lies under cloth heaped higher than a fixed lift reaches."""
    viewer = Viewer(fresh_viser, "secret")
    view_id, token = viewer.open_view(user_id=1)
    client = BoundClient(viewer, token)
    try:
        _until(lambda: viewer.state(view_id, 1)["connected"])
        xyz, pair = _sheet_with_a_heap()
        viewer.show(view_id, 1, 7, xyz, np.full(xyz.shape, 128, np.uint8), pair)
        viewer.set_overlay(view_id, 1, Overlay(pairs=[OverlayPair(name="A", xyz=tuple(map(tuple, pair.tolist())))]))
        view = viewer._own(view_id, 1)
        nodes = view.client.scene._handle_from_node_name  # what viser sent this client, by node name
        viewer.wait_drawn()  # drawn after set_overlay answered
        ends = np.array([nodes[f"/sample/7/overlay/pairA/{side}"].position for side in "LR"])  # (2, 3)
        line = np.asarray(nodes["/sample/7/overlay/pairA"].points, np.float64)[0]  # (2, 3)
        eye = view.eye
    finally:
        client.close()
    assert _hidden_by(xyz, eye, pair[0], MARKER_RADIUS_M / 2) > 0  # the fold does hide the point itself
    for point, end in zip(pair, ends):
        sight = (point - eye) / np.linalg.norm(point - eye)
        assert np.linalg.norm(np.cross(end - eye, sight)) < 1e-6, "the marker left its point's pixel"
    np.testing.assert_allclose(line, ends, atol=1e-6)
    for share in np.linspace(0.0, 1.0, 21):
        target = (1 - share) * line[0] + share * line[1]
        assert _hidden_by(xyz, eye, target, MARKER_RADIUS_M / 2) == 0, f"the line is hidden {share:.2f} of the way"


def test_a_judgements_view_update_looks_its_lease_up_at_most_once_a_second(fresh_viser, monkeypatch):
    """Sixteen judgements' overlays need the lease looked up once, not sixteen times: the view
    trusts a lease it found live within LEASE_CHECK_S, for that token and sample only."""
    import app.viewer as viewer_module

    viewer = Viewer(fresh_viser, "secret")
    view_id, _ = viewer.open_view(user_id=1)
    xyz, rgb = _shirt(500)
    viewer.show(view_id, 1, 7, xyz, rgb, np.zeros((0, 3), np.float32))
    assert not viewer.shows_lease(view_id, 1, "lease-token")  # never checked
    viewer.lease_checked(view_id, 1, "lease-token")
    assert viewer.shows_lease(view_id, 1, "lease-token")
    assert not viewer.shows_lease(view_id, 1, "another-token")
    now = time.monotonic()
    monkeypatch.setattr(viewer_module.time, "monotonic", lambda: now + viewer_module.LEASE_CHECK_S + 0.1)
    assert not viewer.shows_lease(view_id, 1, "lease-token")  # a second on: looked up again
    monkeypatch.undo()
    viewer.lease_checked(view_id, 1, "lease-token")
    viewer.show(view_id, 1, 8, xyz, rgb, np.zeros((0, 3), np.float32))  # another sample: its lease is another
    assert not viewer.shows_lease(view_id, 1, "lease-token")
    with pytest.raises(Forbidden):
        viewer.shows_lease(view_id, 2, "lease-token")
