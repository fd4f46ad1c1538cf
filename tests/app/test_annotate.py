"""The annotation page and its 3D view's binding, without a browser."""

import json
import re
import time

import numpy as np
import pytest
from factories import PASSWORD, make_samples

from app import create_app
from app.annotate import ACTION_KEYS, nocs_words
from app.viewer import Overlay, View, Viewer, handshake_request, nearest_point
from store.enums import AnnotationAction
from store.models import Sample
from store.errors import Forbidden
from store.payloads import POINT_COUNTS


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
    answer = {"action": "fold1", "action_points": [*picks, *table]}
    response = client.post("/api/submit", json={"token": grant["token"], "idempotency_key": "t", "annotation": answer})
    assert response.status_code == 200, response.get_json()


def test_a_click_for_a_place_target_lands_where_the_ray_meets_the_table():
    cloud = np.array([[0.0, 0.0, 0.01], [0.1, 0.0, 0.01]], np.float32)
    view = View(id="v", user_id=1, xyz=cloud, overlay=Overlay(capacity=4, table_targets=[2, 3]))
    origin, direction = np.array([0.0, 0.0, 1.0]), np.array([0.5, 0.0, -1.0])
    assert view.target_point(0, origin, np.array([0.1, 0.0, -1.0])) == pytest.approx((0.1, 0.0, 0.01))  # a pick snaps to the cloth
    assert view.target_point(2, origin, direction) == pytest.approx((0.5, 0.0, 0.0))  # a place meets z = 0
    assert view.target_point(2, origin, np.array([0.0, 0.0, 1.0])) is None  # a ray that never meets the table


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
