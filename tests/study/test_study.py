import csv
import io
import json
import threading
import time

import numpy as np
import pytest

pytest.importorskip("mitsuba")
pytest.importorskip("fastapi")

from photocal.study.pairs import PairConfig, make_pairs  # noqa: E402

W, H = 120, 90


@pytest.fixture(scope="module")
def pairs_dir(tmp_path_factory):
    """22 real pairs (2 sentinels) rendered small from a labelled folder of synthetic photos."""
    from manhattan import manhattan_image

    from photocal.camera import Camera
    from photocal.imageio import write_image

    root = tmp_path_factory.mktemp("study")
    photos = root / "photos"
    photos.mkdir()
    labels = []
    for i, (v, p, r) in enumerate([(55, -8, 2), (65, -12, -4), (45, -5, 0), (60, -15, 6)]):
        cam = Camera.from_vfov(320, 240, *np.radians([v, p, r]))
        write_image(photos / f"p{i}.png", manhattan_image(cam, seed=i, n=40))
        labels.append({"file": f"p{i}.png", "vfov_deg": v, "pitch_deg": p, "roll_deg": r})
    (photos / "labels.json").write_text(json.dumps(labels))
    out = root / "pairs"
    cfg = PairConfig(n=22, size=(W, H), spp=2, objects=("sphere", "cone", "barrel"))
    made = make_pairs(photos, out, cfg, progress=False)
    assert len(made) == 22
    return out


def test_pairs_keep_location_and_size(pairs_dir):
    pairs = [json.loads(x) for x in (pairs_dir / "manifest.jsonl").read_text().splitlines()]
    assert sum(p["sentinel"] for p in pairs) == 2
    checked = 0
    for p in pairs:
        t, d = p["truth"], p["distorted"]
        moved = [k for k in ("vfov_deg", "pitch_deg", "roll_deg") if abs(t[k] - d[k]) > 1e-9]
        assert sorted(m[:-4] for m in moved) == sorted(p["distorted_params"])
        if not p["sentinel"]:
            assert (5 <= abs(t["vfov_deg"] - d["vfov_deg"]) <= 55) or "vfov" not in moved[0]
        for o in p["objects"]:
            a, b = o["truth_mask"], o["distorted_mask"]
            assert a["visible"] and b["visible"]
            if p["sentinel"] or a["height_px"] < 12:
                continue
            assert abs(a["bottom"] - b["bottom"]) <= 0.08 * H
            assert abs(a["centre_x"] - b["centre_x"]) <= 0.1 * W
            assert 0.88 <= b["height_px"] / a["height_px"] <= 1.12
            checked += 1
    assert checked >= 10
    # Resumable: a rerun makes nothing new.
    before = (pairs_dir / "manifest.jsonl").read_text()
    cfg = PairConfig(n=22, size=(W, H), spp=2, objects=("sphere", "cone", "barrel"))
    make_pairs(pairs_dir.parent / "photos", pairs_dir, cfg, progress=False)
    assert (pairs_dir / "manifest.jsonl").read_text() == before


@pytest.fixture
def client(pairs_dir, tmp_path):
    from fastapi.testclient import TestClient

    from photocal.study.app import create_app

    app = create_app(pairs_dir, tmp_path / "study.sqlite", "s3cret-token", seed=0)
    return TestClient(app), app.state.store


def _answers(store, batch, truth_for_sentinels=True, truth_for_rest=True):
    items = json.loads(store.batch(batch)["items"])
    out = {}
    for k, item in enumerate(items):
        sentinel = store.pairs[item["pair_id"]]["sentinel"]
        want_truth = truth_for_sentinels if sentinel else truth_for_rest
        side = item["truth_side"]
        out[f"c{k}"] = side if want_truth else ("B" if side == "A" else "A")
    return out


def test_a_batch_is_stored_once_and_malformed_ones_are_refused(client):
    c, store = client
    r = c.post("/start", data={"participant": "p1"}, follow_redirects=False)
    assert r.status_code == 303
    batch = r.headers["location"].rsplit("/", 1)[1]
    page = c.get(f"/batch/{batch}").text
    assert page.count("type='radio'") == 40 and "ignore" in page.lower()
    items = json.loads(store.batch(batch)["items"])
    assert len(items) == 20 and sum(store.pairs[i["pair_id"]]["sentinel"] for i in items) == 2
    answers = _answers(store, batch)
    bad = dict(answers)
    bad.pop("c3")
    assert c.post(f"/batch/{batch}", data=bad).status_code == 422
    assert c.post(f"/batch/{batch}", data={**answers, "c0": "C"}).status_code == 422
    assert c.post(f"/batch/{batch}", data=answers).status_code == 200
    assert c.post(f"/batch/{batch}", data=answers).status_code == 409  # duplicate
    assert c.post("/batch/nope", data=answers).status_code == 404
    s = store.stats()
    assert s["votes"] == 20 and s["accepted_votes"] == 20 and s["batches_submitted"] == 1


def test_participant_failing_sentinels_is_blocked(client):
    c, store = client
    r = c.post("/start", data={"participant": "careless"}, follow_redirects=False)
    batch = r.headers["location"].rsplit("/", 1)[1]
    r = c.post(f"/batch/{batch}", data=_answers(store, batch, truth_for_sentinels=False))
    assert "id='blocked'" in r.text
    assert c.post("/start", data={"participant": "careless"}).status_code == 403
    assert store.stats()["blocked"] == 1 and store.stats()["accepted_votes"] == 0
    assert c.post("/start", data={"participant": "bad id!"}).status_code == 422


def test_admin_needs_its_token_and_exports_csv(client):
    c, store = client
    r = c.post("/start", data={"participant": "p2"}, follow_redirects=False)
    batch = r.headers["location"].rsplit("/", 1)[1]
    c.post(f"/batch/{batch}", data=_answers(store, batch))
    assert c.get("/admin").status_code == 401
    assert c.get("/admin?token=wrong-token").status_code == 401
    assert c.get("/admin/export.csv").status_code == 401
    assert "votes" in c.get("/admin?token=s3cret-token").text
    rows = list(
        csv.DictReader(
            io.StringIO(c.get("/admin/export.csv", headers={"x-admin-token": "s3cret-token"}).text)
        )
    )
    assert len(rows) == 20 and all(r["chose_truth"] == "1" for r in rows)
    assert {"truth_vfov_deg", "distorted_roll_deg", "distorted_params"} <= set(rows[0])


def test_analysis_writes_figures_and_records(client, tmp_path):
    from photocal.perceptual import fit_measure
    from photocal.study.analysis import pair_records, write_analysis

    c, store = client
    for pid in ("a", "b"):
        r = c.post("/start", data={"participant": pid}, follow_redirects=False)
        batch = r.headers["location"].rsplit("/", 1)[1]
        c.post(f"/batch/{batch}", data=_answers(store, batch, truth_for_rest=pid == "a"))
    records = pair_records(store.db, list(store.pairs.values()))
    assert records and all(r["votes"] >= 1 for r in records)
    written = write_analysis(records, tmp_path / "analysis")
    assert (tmp_path / "analysis" / "sensitivity_curves.png").stat().st_size > 1000
    assert (tmp_path / "analysis" / "error_value_maps.svg").exists() and len(written) == 5
    if len(records) >= 15:
        fit_measure(records)


def test_end_to_end_in_headless_chromium(pairs_dir, tmp_path, chromium, free_port):
    """A participant fills in a whole batch in a real browser; the votes land in SQLite."""
    import uvicorn
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support import expected_conditions as ec
    from selenium.webdriver.support.ui import WebDriverWait

    from photocal.study.app import create_app

    app = create_app(pairs_dir, tmp_path / "e2e.sqlite", "s3cret-token", seed=1)
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="error"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    for _ in range(100):
        if server.started:
            break
        time.sleep(0.05)
    browser = chromium()
    try:
        browser.get(f"http://127.0.0.1:{port}/")
        browser.find_element(By.ID, "participant").send_keys("browser-1")
        browser.find_element(By.ID, "start").click()
        wait = WebDriverWait(browser, 20)
        wait.until(ec.url_contains("/batch/"))
        imgs = browser.find_elements(By.TAG_NAME, "img")
        assert len(imgs) == 40
        assert all(
            browser.execute_script("return arguments[0].naturalWidth", i) == W for i in imgs[:4]
        )  # the pair images really load
        store = app.state.store
        batch = browser.current_url.rsplit("/", 1)[1]
        for k, choice in _answers(store, batch).items():  # an attentive participant
            browser.find_element(By.ID, f"{k}{choice}").click()
        browser.find_element(By.ID, "submit").click()
        assert wait.until(ec.visibility_of_element_located((By.ID, "done")))
        s = store.stats()
        assert s["votes"] == 20 and s["accepted_votes"] == 20 and s["blocked"] == 0
        browser.find_element(By.ID, "next").click()  # the next batch comes up
        wait.until(
            lambda b: "/batch/" in b.current_url and b.current_url.rsplit("/", 1)[1] != batch
        )
    finally:
        server.should_exit = True
        thread.join(timeout=10)
