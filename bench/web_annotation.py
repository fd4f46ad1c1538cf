"""How fast the annotation API answers 1 and 16 concurrent annotators, over real HTTP.

Each client does what the annotation page does for a fling sample, through the same
endpoints: lease (into its 3D view), fetch the sample with its 20k-point cloud, one view
update per judgement (16 comparisons + best-vs-all), submit. Prints, per concurrency: time
from lease to sample payload, per-judgement request latency p50/p99, submit p50, payload
bytes per sample, and the keys/clicks a fling sample takes on the page; the baseline is a
bare ``GET /api/whoami`` round trip measured in the same run.

    .venv/bin/python bench/web_annotation.py [--samples-per-client 4]
"""

from __future__ import annotations

import argparse
import http.client
import json
import re
import sys
import tempfile
import threading
import time
from pathlib import Path

import logging

import numpy as np
from waitress.server import create_server

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.append(str(ROOT / "tests"))  # after the root, so tests/app never shadows app
from factories import make_accounts, make_samples  # noqa: E402  (realistic samples, as in the tests)

from app import create_app  # noqa: E402
from app.viewer import start_viewer  # noqa: E402
from store.accounts import create_token  # noqa: E402
from store.db import Database  # noqa: E402
from store.migrate import upgrade  # noqa: E402

CONCURRENCY = (1, 16)


class Client:
    """One annotator's keep-alive HTTP connection with their API token."""

    def __init__(self, port: int, token: str) -> None:
        self.connection = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
        self.headers = {"Authorization": f"Bearer {token}", "Content-Type": "application/json"}

    def call(self, method: str, path: str, body: dict | None = None, **headers: str) -> tuple[bytes, float]:
        start = time.perf_counter()
        self.connection.request(method, path, body=None if body is None else json.dumps(body),
                                headers={**self.headers, **headers})
        response = self.connection.getresponse()
        data = response.read()
        if response.status >= 400:
            raise RuntimeError(f"{method} {path}: {response.status} {data[:200]!r}")
        return data, time.perf_counter() - start


def annotate(client: Client, view: str, samples: int, stats: dict[str, list[float]]) -> None:
    for n in range(samples):
        start = time.perf_counter()
        leased, _ = client.call("POST", "/api/lease", {"view": view})
        grant = json.loads(leased)["lease"]
        payload, _ = client.call("GET", "/api/sample?arrays=xyz,rgb", **{"X-Lease-Token": grant["token"]})
        stats["lease_to_payload"].append(time.perf_counter() - start)
        stats["payload_bytes"].append(len(payload))
        sample = json.loads(payload)
        own = sample["suggested_points"]["fling"]
        comparisons = []
        for question in sample["comparisons"]:
            shown = [question[question["shown_first"]], question["second" if question["shown_first"] == "first" else "first"]]
            overlay = {"pairs": [{"name": "A", "xyz": shown[0]["xyz"]}, {"name": "B", "xyz": shown[1]["xyz"]}]}
            _, seconds = client.call("POST", f"/api/view/{view}", {"token": grant["token"], "overlay": overlay})
            stats["judgement"].append(seconds)
            comparisons.append({"first": question["first"], "second": question["second"], "label": "first_better",
                                "shown_first": question["shown_first"], "source": "ranking"})
        _, seconds = client.call("POST", f"/api/view/{view}", {"token": grant["token"], "overlay": {
            "pairs": [{"name": "A", "xyz": own}], "show_candidates": True}})
        stats["judgement"].append(seconds)
        stats["comparisons"].append(len(comparisons))
        answer = {"action": "fling", "action_points": own, "comparisons": comparisons, "best_vs_all": True}
        _, seconds = client.call("POST", "/api/submit", {"token": grant["token"], "idempotency_key": f"bench-{grant['lease_id']}-{n}",
                                                          "annotation": answer})
        stats["submit"].append(seconds)


def open_view(client: Client) -> str:
    page, _ = client.call("GET", "/annotate/")
    config = json.loads(re.search(rb'id="annotate-config">(.*?)</script>', page, re.S).group(1))
    return config["view"]


def run(port: int, tokens: list[str], samples_per_client: int) -> dict[str, list[float]]:
    clients = [Client(port, token) for token in tokens]
    views = [open_view(client) for client in clients]
    stats: dict[str, list[float]] = {key: [] for key in ("lease_to_payload", "payload_bytes", "judgement", "submit", "comparisons")}
    per_client = [{key: [] for key in stats} for _ in clients]
    threads = [threading.Thread(target=annotate, args=(client, view, samples_per_client, mine))
               for client, view, mine in zip(clients, views, per_client)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    for mine in per_client:
        for key, values in mine.items():
            stats[key].extend(values)
    return stats


def whoami_p50(port: int, token: str, repeats: int = 200) -> float:
    client = Client(port, token)
    return float(np.median([client.call("GET", "/api/whoami")[1] for _ in range(repeats)]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples-per-client", type=int, default=4)
    args = parser.parse_args()
    logging.getLogger("waitress.queue").setLevel(logging.ERROR)  # "task queue depth" is expected here
    folder = Path(tempfile.mkdtemp(prefix="foldloop-bench-web-"))
    url = f"sqlite:///{folder / 'foldloop.db'}"
    upgrade(url)
    db = Database(url)
    app = create_app({"DATABASE_URL": url, "BLOB_DIR": str(folder / "blobs"), "SECRET_KEY": "bench",
                      "WTF_CSRF_ENABLED": False, "GOLD_RATE": 0.0})
    accounts = make_accounts(db, annotators=max(CONCURRENCY))
    total = sum(CONCURRENCY) * args.samples_per_client
    print(f"seeding {total} fling samples of 20k points ...", flush=True)
    make_samples(db, app.extensions["foldloop.store"][1], total)
    tokens = [create_token(db, user.username, "bench")[1] for user in accounts.annotators]
    viewer = start_viewer(app, "127.0.0.1", 0)
    server = create_server(app, host="127.0.0.1", port=0, threads=16)
    threading.Thread(target=server.run, daemon=True).start()
    port = server.effective_port
    baseline = whoami_p50(port, tokens[0])
    print(f"baseline: GET /api/whoami p50 {1000 * baseline:.2f} ms")
    for concurrency in CONCURRENCY:
        stats = run(port, tokens[:concurrency], args.samples_per_client)
        lease = np.asarray(stats["lease_to_payload"]) * 1000
        judgement = np.asarray(stats["judgement"]) * 1000
        submit = np.asarray(stats["submit"]) * 1000
        print(f"{concurrency:>2} clients, {len(lease)} samples: lease->payload p50 {np.median(lease):.1f} ms "
              f"(x{np.median(lease) / 1000 / baseline:.1f} whoami), p99 {np.percentile(lease, 99):.1f} ms; "
              f"judgement p50 {np.median(judgement):.2f} ms (x{np.median(judgement) / 1000 / baseline:.1f}), "
              f"p99 {np.percentile(judgement, 99):.2f} ms; submit p50 {np.median(submit):.1f} ms; "
              f"payload {np.mean(stats['payload_bytes']) / 1024:.0f} KiB/sample")
    comparisons = int(np.median(stats["comparisons"]))
    # on the page: f (fling), a (accept the model's pair) or 2 clicks, one key per comparison,
    # y/n for best-vs-all, Enter to submit
    print(f"a fling sample on the page: {comparisons + 4} keys and 0 clicks accepting the model's pair, "
          f"or {comparisons + 3} keys and 2 clicks picking one's own")
    server.close()
    viewer.server.stop()


if __name__ == "__main__":
    main()
