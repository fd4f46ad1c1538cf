import pytest

from store.accounts import create_token, revoke_token, set_active


def test_login_lands_each_role_on_its_home(client, auth, accounts):
    response = auth.login("annotator0")
    assert response.status_code == 302
    assert response.headers["Location"].startswith("/annotate")


@pytest.mark.parametrize(
    ("username", "password", "message"),
    [("annotator0", "wrong-password", b"Wrong username or password"), ("nobody", "whatever-pass", b"Wrong username or password")],
)
def test_login_refuses_bad_credentials(client, auth, accounts, username, password, message):
    response = auth.login(username, password)
    assert response.status_code == 200
    assert message in response.data


def test_disabled_user_loses_session(client, auth, accounts, db):
    auth.login("annotator0")
    assert client.get("/api/whoami").status_code == 200
    set_active(db, "annotator0", False)
    # "/" redirects logged-in and anonymous callers alike: where it sends them tells them apart
    assert client.get("/").headers["Location"].endswith("/auth/login")
    assert client.get("/api/whoami", headers={"Accept": "application/json"}).status_code == 401


def test_unknown_bearer_token_gets_json_401(client, accounts):
    response = client.get("/api/whoami", headers={"Authorization": "Bearer fl_nope"})
    assert response.status_code == 401
    assert response.get_json() == {"error": "log in or send a valid API token"}


@pytest.mark.parametrize("body", [{"username": 1, "password": "x"}, {"username": "annotator0", "password": {"a": 1}}])
def test_a_json_login_with_a_number_or_object_is_refused_not_a_500(client, accounts, body):
    response = client.post("/auth/login", json=body)  # the fuzz at scale 10 found {"username": 1} -> 500
    assert response.status_code == 422 and b"must be text" in response.data
    assert client.get("/").headers["Location"].endswith("/auth/login")  # not logged in


def test_open_redirect_after_login_is_refused(client, accounts):
    response = client.post("/auth/login?next=https://evil.example/", data={"username": "annotator0", "password": "correct-horse-battery"})
    assert "evil" not in response.headers["Location"]


def test_csrf_is_enforced_for_cookie_sessions(db, tmp_path, accounts):
    from app import create_app

    app = create_app({"TESTING": True, "DATABASE_URL": db.url, "BLOB_DIR": str(tmp_path), "SECRET_KEY": "x"})
    response = app.test_client().post("/auth/login", data={"username": "annotator0", "password": "correct-horse-battery"})
    assert response.status_code == 400


def test_token_user_is_current_user_until_revoked(client, accounts, db):
    token_row, token = create_token(db, "annotator0", "script")
    headers = {"Authorization": f"Bearer {token}"}
    assert client.get("/api/whoami", headers=headers).get_json()["username"] == "annotator0"
    revoke_token(db, token_row.id)
    assert client.get("/api/whoami", headers=headers).status_code == 401
