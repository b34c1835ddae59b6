import csv
import io
import json
import re
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

pytest.importorskip("mitsuba")
pytest.importorskip("fastapi")

from photocal.study.pairs import PairConfig, make_pairs  # noqa: E402

W, H = 120, 90


def _pair_config(**kw):
    """22 pairs (4 sentinels: 2 for the practice) at 120x90: objects at least 8 px tall,
    sentinels' 12."""
    return PairConfig(**{"n": 22, "size": (W, H), "spp": 2, "objects": ("sphere", "cone", "barrel"),
                         "min_object_px": 8, "min_sentinel_object_px": 12, "sentinel_every": 5,
                         **kw})  # fmt: skip


@pytest.fixture(scope="module")
def pairs_dir(tmp_path_factory):
    """22 real pairs (4 sentinels) rendered small from a labelled folder of synthetic photos."""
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
    made = make_pairs(photos, out, _pair_config(), progress=False)
    assert len(made) == 22
    return out


def test_pairs_keep_location_and_size(pairs_dir):
    pairs = [json.loads(x) for x in (pairs_dir / "manifest.jsonl").read_text().splitlines()]
    assert sum(p["sentinel"] for p in pairs) == 4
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
    for p in pairs:  # objects too small to judge were redrawn
        least = 12 if p["sentinel"] else 8
        assert all(o[m]["height_px"] >= least for o in p["objects"]
                   for m in ("truth_mask", "distorted_mask"))  # fmt: skip
    # Resumable: a rerun makes nothing new.
    before = (pairs_dir / "manifest.jsonl").read_text()
    make_pairs(pairs_dir.parent / "photos", pairs_dir, _pair_config(), progress=False)
    assert (pairs_dir / "manifest.jsonl").read_text() == before


def test_pairs_with_objects_too_small_to_judge_are_not_made(pairs_dir, tmp_path, capsys):
    cfg = _pair_config(n=2, min_object_px=200, min_sentinel_object_px=200)
    assert make_pairs(pairs_dir.parent / "photos", tmp_path / "none", cfg, progress=False) == []
    err = capsys.readouterr().err
    assert "skipped pair 0" in err and "no ground visible" in err


def test_a_pair_set_grows_in_n_and_refuses_other_settings(pairs_dir, tmp_path):
    import shutil

    out = tmp_path / "pairs"
    shutil.copytree(pairs_dir, out)
    before = {p.name: p.read_bytes() for p in (out / "images").iterdir()}
    made = make_pairs(pairs_dir.parent / "photos", out, _pair_config(n=24), progress=False)
    assert [d["pair_id"] for d in made] == list(range(24))
    after = {p.name: p.read_bytes() for p in (out / "images").iterdir()}
    assert {k: v for k, v in after.items() if k in before} == before
    assert len(after) == len(before) * 24 // 22  # the two new pairs' images alone were made
    for cfg, says in ((_pair_config(n=22), "(n; a set may only grow"),
                      (_pair_config(n=24, spp=4), "(spp; a set")):  # fmt: skip
        with pytest.raises(ValueError, match=re.escape(says)):
            make_pairs(pairs_dir.parent / "photos", out, cfg, progress=False)


TOKEN = "s3cret-admin-token"


def _config(**kw):
    from photocal.study.store import StudyConfig

    return StudyConfig(**{"batch_size": 8, "sentinels_per_batch": 2, "votes_per_pair": 3, **kw})


@pytest.fixture
def app(pairs_dir, tmp_path):
    from photocal.study.app import create_app

    return create_app(
        pairs_dir, tmp_path / "study.sqlite", TOKEN, seed=0, config=_config(),
        completion_url="https://platform.example/done?cc={code}", id_param="PROLIFIC_PID",
    )  # fmt: skip


def _client(app):
    from fastapi.testclient import TestClient

    return TestClient(app, base_url="http://127.0.0.1")


def _enter(c, platform_id=None):
    """Consent (or a platform's redirect) then start: -> the batch id."""
    if platform_id:
        r = c.get(f"/?PROLIFIC_PID={platform_id}", follow_redirects=False)
        assert r.status_code == 303, r.text
    else:
        assert (
            c.post("/consent", data={"consent": "yes"}, follow_redirects=False).status_code == 303
        )
    r = c.post("/start", follow_redirects=False)
    assert r.status_code == 303 and "/batch/" in r.headers["location"], r.text
    return r.headers["location"].rsplit("/", 1)[1]


def _start(c):
    r = c.post("/start", follow_redirects=False)
    assert r.status_code == 303, r.text
    return r.headers["location"].rsplit("/", 1)[1]


def _answers(store, batch, participant, truth_for_sentinels=True, truth_for_rest=True):
    items = json.loads(store.batch(batch, participant)["items"])
    out = {}
    for k, item in enumerate(items):
        sentinel = store.pairs[item["pair_id"]]["sentinel"]
        want_truth = truth_for_sentinels if sentinel else truth_for_rest
        side = item["truth_side"]
        out[f"c{k}"] = side if want_truth else ("B" if side == "A" else "A")
        out[f"t{k}"] = str(1500 + k)
    return out


def _me(c, store):
    return store.participant_of(c.cookies.get("photocal_study") and _sid(c, store))


def _sid(c, store):
    import base64

    from itsdangerous import TimestampSigner

    raw = TimestampSigner(store.secret).unsign(c.cookies["photocal_study"])
    return json.loads(base64.b64decode(raw))["sid"]


def test_consent_comes_first_and_a_batch_is_stored_once(app):
    store, c = app.state.store, _client(app)
    page = c.get("/").text
    assert "What we keep" in page and "name='consent'" in page
    assert c.post("/start", follow_redirects=False).headers["location"] == "/"  # no consent yet
    assert c.post("/consent", data={}).status_code == 422
    batch = _enter(c)
    pid = _me(c, store)
    assert pid.startswith("anon-") and "Practice" in c.get("/practice").text
    page = c.get(f"/batch/{batch}").text
    assert page.count("type='radio'") == 16 and "ignore" in page.lower()
    items = json.loads(store.batch(batch, pid)["items"])
    assert len(items) == 8 and sum(store.pairs[i["pair_id"]]["sentinel"] for i in items) == 2
    answers = _answers(store, batch, pid)
    bad = dict(answers)
    bad.pop("c3")
    assert c.post(f"/batch/{batch}", data=bad).status_code == 422
    assert c.post(f"/batch/{batch}", data={**answers, "c0": "C"}).status_code == 422
    r = c.post(f"/batch/{batch}", data={**answers, "screen_w": "1920", "screen_h": "1080"})
    assert r.status_code == 200 and "id='done'" in r.text
    assert c.post(f"/batch/{batch}", data=answers).status_code == 409  # duplicate
    assert c.post("/batch/nope", data=answers).status_code == 404
    s = store.stats()
    assert s["votes"] == 8 and s["accepted_votes"] == 8 and s["batches_submitted"] == 1
    rows = list(csv.DictReader(io.StringIO(store.export_csv())))
    assert {r["response_ms"] for r in rows} >= {"1500"} and rows[0]["screen_w"] == "1920"
    # Finishing gives the completion code and the platform's link.
    done = c.post("/finish").text
    code = store.completion_code(pid)
    assert f"<strong id='code'>{code}</strong>" in done and f"cc={code}" in done


def test_nobody_gets_or_submits_someone_elses_batch(app):
    store = app.state.store
    alice, mallory = _client(app), _client(app)
    batch = _enter(alice, platform_id="P-alice")
    # Mallory knows Alice's platform id: it is bound to Alice's session, not given to her.
    r = mallory.get("/?PROLIFIC_PID=P-alice")
    assert r.status_code == 403 and "another browser session" in r.text
    assert mallory.post("/start", follow_redirects=False).headers["location"] == "/"
    answers = _answers(store, batch, "P-alice", truth_for_sentinels=False)
    assert mallory.get(f"/batch/{batch}").status_code == 404
    assert mallory.post(f"/batch/{batch}", data=answers).status_code == 404
    img = re.search(r"src='(/img/[^']+)'", alice.get(f"/batch/{batch}").text).group(1)
    assert mallory.get(img).status_code == 404 and alice.get(img).status_code == 200
    # Alice is neither blocked nor robbed of her votes.
    r = alice.post(f"/batch/{batch}", data=_answers(store, batch, "P-alice"))
    assert "id='done'" in r.text and store.stats()["blocked"] == 0


def test_the_page_does_not_give_the_answer_away(app, pairs_dir):
    store, c = app.state.store, _client(app)
    batch = _enter(c)
    page = c.get(f"/batch/{batch}").text
    assert "truth" not in page and "distorted" not in page and "images/" not in page
    tokens = re.findall(r"src='/img/([^']+)'", page)
    assert len(tokens) == 16 == len(set(tokens))
    # The files are the pair's, in the order the hidden truth side says.
    items = json.loads(store.batch(batch, _me(c, store))["items"])
    for item, (a, b) in zip(items, zip(tokens[::2], tokens[1::2])):
        pair = store.pairs[item["pair_id"]]
        truth = a if item["truth_side"] == "A" else b
        assert c.get(f"/img/{truth}").content == (pairs_dir / pair["truth_file"]).read_bytes()


def test_invitation_links_bind_one_session(app):
    store = app.state.store
    (pid, token), *_ = store.invite(2)
    first, second = _client(app), _client(app)
    assert first.get(f"/invite/{token}", follow_redirects=False).status_code == 303
    assert _me(first, store) == pid
    assert second.get(f"/invite/{token}").status_code == 403
    assert second.get(f"/invite/{token[:-1]}x").status_code == 404  # a forged signature
    assert second.get(f"/invite/{pid}.0000").status_code == 404


def test_admin_tokens_never_cause_a_500_and_stay_out_of_urls(app):
    c = _client(app)
    for given in ("wrong-token", "\u00e9", "%C3%A9", "x" * 5000):
        assert c.get("/admin", params={"token": given}).status_code == 401
    for raw in (b"Bearer \xc3\xa9\xff", b"Bearer wrong", b"Basic YWJj"):
        assert c.get("/admin", headers=[(b"authorization", raw)]).status_code == 401
    assert c.get("/admin", params={"token": TOKEN}).status_code == 401  # not from a URL
    assert c.get("/admin/export.csv").status_code == 401
    bearer = {"authorization": f"Bearer {TOKEN}"}
    assert "votes" in c.get("/admin", headers=bearer).text
    assert c.post("/admin/login", data={"token": "\u00e9\u00e9"}).status_code == 401
    page = c.post("/admin/login", data={"token": TOKEN}).text  # the form: a session flag
    assert "Study progress" in page and TOKEN not in page and "token=" not in page
    assert c.get("/admin/export.csv").status_code == 200
    assert c.get("/openapi.json").status_code == 404 and c.get("/docs").status_code == 404


def test_a_participant_never_judges_a_pair_twice_and_the_study_completes(pairs_dir, tmp_path):
    from photocal.study.app import create_app

    app = create_app(pairs_dir, tmp_path / "s.sqlite", TOKEN, seed=3,
                     config=_config(votes_per_pair=1))  # fmt: skip
    store, c = app.state.store, _client(app)
    seen, graded = [], set()
    batch = _enter(c)
    pid = _me(c, store)
    while True:
        items = json.loads(store.batch(batch, pid)["items"])
        seen += [i["pair_id"] for i in items if not store.pairs[i["pair_id"]]["sentinel"]]
        graded |= {i["pair_id"] for i in items if store.pairs[i["pair_id"]]["sentinel"]}
        c.post(f"/batch/{batch}", data=_answers(store, batch, pid))
        r = c.post("/start", follow_redirects=False)
        if r.status_code != 303:
            break
        batch = r.headers["location"].rsplit("/", 1)[1]
    assert len(seen) == len(set(seen)) == len(store.regular)  # every pair once, none twice
    # the practice's pairs, whose answers it shows, are never graded
    assert len(store.practice) == 2 and graded and not graded & set(store.practice)
    practised = c.get("/practice").text
    assert all(f"/practice-image/{p}/" in practised for p in store.practice)
    assert all(c.get(f"/practice-image/{p}/truth").status_code == 404 for p in graded)
    assert "the study is complete" in r.text and "id='code'" in r.text
    assert store.stats()["pairs_complete"] == len(store.regular)
    other = _client(app)
    other.post("/consent", data={"consent": "yes"})
    assert "the study is complete" in other.post("/start").text


def test_request_bodies_are_limited(app):
    c = _client(app)
    _enter(c)
    t0 = time.monotonic()
    big = {f"f{i}": "x" * 1_000_000 for i in range(400)}
    r = c.post("/consent", data=big)
    assert r.status_code == 413 and time.monotonic() - t0 < 20


def test_a_held_database_lock_does_not_freeze_the_site(pairs_dir, tmp_path, free_port):
    """Another process holds the database for 3 s: a submit waits; other pages do not."""
    import sqlite3

    import httpx

    from photocal.study.app import create_app

    app = create_app(pairs_dir, tmp_path / "lock.sqlite", TOKEN, seed=0, config=_config())
    port = free_port()
    stop = _serve(app, port)
    base = f"http://127.0.0.1:{port}"
    try:
        with httpx.Client(base_url=base, timeout=30, follow_redirects=True) as c:
            c.post("/consent", data={"consent": "yes"})
            batch = c.post("/start").url.path.rsplit("/", 1)[1]
            store = app.state.store
            pid = store.participant_of(_sid(c, store))
            answers = _answers(store, batch, pid)
            lock = sqlite3.connect(store.db, isolation_level=None)
            lock.execute("BEGIN EXCLUSIVE")
            result = {}

            def submit():
                t0 = time.monotonic()
                result["status"] = c.post(f"/batch/{batch}", data=answers).status_code
                result["seconds"] = time.monotonic() - t0

            waiting = threading.Thread(target=submit)
            waiting.start()
            time.sleep(0.3)
            t0 = time.monotonic()
            assert httpx.get(base + "/", timeout=30).status_code == 200
            assert time.monotonic() - t0 < 1.0  # the event loop is free
            time.sleep(2.7)
            lock.execute("COMMIT")
            lock.close()
            waiting.join(30)
            assert result["status"] == 200 and result["seconds"] >= 2.5
    finally:
        stop()


def test_screening_blocks_random_clickers_and_spares_attentive_people(tmp_path):
    """The real store, 400 simulated random clickers (two batches each) and 200 attentive
    participants (ten batches, 5 % lapses), with the default batch of 25 and 7 sentinels."""
    from photocal.study.store import StudyConfig, StudyStore

    pairs = [{"pair_id": i, "sentinel": i % 10 == 9, "truth_file": "t", "distorted_file": "d"}
             for i in range(400)]  # fmt: skip
    store = StudyStore(tmp_path / "sim.sqlite", pairs, StudyConfig(votes_per_pair=10**6), seed=0)
    rng = np.random.default_rng(0)

    def run(name, batches, lapse):
        sid = f"session-{name}"
        pid = store.bind(sid)
        for _ in range(batches):
            batch = store.start_batch(pid)
            items = json.loads(store.batch(batch, pid)["items"])
            answers = {}
            for k, item in enumerate(items):
                wrong = rng.random() < lapse
                side = item["truth_side"]
                answers[f"c{k}"] = ("B" if side == "A" else "A") if wrong else side
            if store.submit(batch, pid, answers)["blocked"]:
                return True
        return False

    random_passed = sum(not run(f"r{i}", 2, 0.5) for i in range(400)) / 400
    attentive_blocked = sum(run(f"a{i}", 10, 0.05) for i in range(200)) / 200
    assert random_passed < 0.05 and attentive_blocked <= 0.02, (random_passed, attentive_blocked)


def test_analysis_skips_votes_for_unknown_pairs_and_writes_figures(app, tmp_path, capsys):
    from photocal.study.analysis import (
        pair_records,
        participant_screening,
        study_votes,
        write_analysis,
    )

    store = app.state.store
    for rest in (True, False):
        c = _client(app)
        batch = _enter(c)
        c.post(f"/batch/{batch}", data=_answers(store, batch, _me(c, store), truth_for_rest=rest))
    known = list(store.pairs.values())
    records = pair_records(store.db, known[1:])  # a manifest missing a pair that has votes
    assert "missing from the manifest" in capsys.readouterr().err
    assert records and all(r["pair_id"] != known[0]["pair_id"] for r in records)
    people = participant_screening(store.db)
    written = write_analysis(records, tmp_path / "analysis", study_votes(store.db), people)
    assert (tmp_path / "analysis" / "sensitivity_curves.png").stat().st_size > 1000
    assert (tmp_path / "analysis" / "error_value_maps.svg").exists()
    assert {p.name for p in written} >= {"records.json", "curves.json", "participants.csv"}


def test_screening_flags_straight_lining_side_bias_and_haste(app):
    from photocal.study.analysis import participant_screening

    store = app.state.store
    kinds = {}
    for kind in ("careful", "always-a", "hasty"):
        c = _client(app)
        for _ in range(3):
            batch = _enter(c) if kind not in kinds else _start(c)
            pid = _me(c, store)
            kinds[kind] = pid
            answers = _answers(store, batch, pid)
            for k in range(8):
                if kind == "always-a" and not store.pairs[json.loads(store.batch(batch, pid)[
                        "items"])[k]["pair_id"]]["sentinel"]:  # fmt: skip
                    answers[f"c{k}"] = "A"
                answers[f"t{k}"] = "300" if kind == "hasty" else "2400"
            c.post(f"/batch/{batch}", data=answers)
    flags = {p["participant"]: p["flags"] for p in participant_screening(store.db)}
    assert flags[kinds["careful"]] == [] and "too fast" in flags[kinds["hasty"]]
    assert "straight-lining" in flags[kinds["always-a"]] or "side bias" in flags[kinds["always-a"]]


def test_curves_split_signs_need_20_votes_and_bound_the_share_over_participants(tmp_path):
    """Synthetic roll-only votes from 60 participants: negative roll errors noticed more than
    positive ones of the same size. The curves keep the two apart, every point has 20 votes or
    more, and the fitted measure file works in photocal perceptual."""
    from photocal.cli import main
    from photocal.perceptual import load_measure
    from photocal.study.analysis import sensitivity_curves, write_analysis

    rng = np.random.default_rng(0)
    records, votes = [], []
    for pid, err in enumerate(np.r_[-np.linspace(2, 20, 20), np.linspace(2, 20, 20)]):
        p_truth = 0.5 + 0.45 * min(1, abs(err) / (10 if err < 0 else 25))
        chose = [(f"u{u}", pid, int(rng.random() < p_truth)) for u in rng.choice(60, 30)]
        votes += chose
        records.append({"pair_id": pid, "truth": [60, 0, 0], "estimate": [60, 0, float(err)],
                        "share": float(np.mean([c for *_, c in chose])), "votes": 30,
                        "distorted_params": ["roll"]})  # fmt: skip
    votes.append(("u0", 999, 1))  # a vote for a pair no record has: ignored
    curves = sensitivity_curves(records, votes)
    roll = curves["roll"]
    assert roll["votes"] == 1200 and roll["pairs"] == 40
    neg, pos = roll["negative"], roll["positive"]
    assert len(neg) == len(pos) == 5
    assert all(p["error"] < 0 for p in neg) and all(p["error"] > 0 for p in pos)
    assert all(p["votes"] >= 20 and p["ci"][0] <= p["share"] <= p["ci"][1] for p in neg + pos)
    assert neg[-1]["share"] > pos[-1]["share"] + 0.1  # the asymmetry survives
    assert curves["vfov"]["negative"] == [] and curves["pitch"]["positive"] == []
    few = sensitivity_curves(records, votes[:300])  # too few votes a bin: fewer, wider points
    assert all(p["votes"] >= 20 for side in ("negative", "positive") for p in few["roll"][side])
    written = write_analysis(records, tmp_path / "a", votes)
    measure = tmp_path / "a" / "measure.json"
    assert measure in written and load_measure(measure).k == 15
    out = subprocess.run(
        [sys.executable, "-m", "photocal.cli", "perceptual", "--truth", "60,0,0", "--estimate",
         "60,0,-12", "--measure", str(measure)], capture_output=True, text=True, check=True,
    )  # fmt: skip
    row = json.loads(out.stdout)
    assert row["measure"].startswith("study votes") and row["sensitivity"] > 50
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "something else"}')
    with pytest.raises(ValueError, match="not a photocal"):
        load_measure(bad)
    assert main(["perceptual", "--truth", "60,0,0", "--estimate", "60,0,5", "--measure",
                 str(bad)]) == 1  # fmt: skip


def test_end_to_end_in_headless_chromium(pairs_dir, tmp_path, chromium, free_port):
    """A participant consents, practises and answers a whole batch with the keyboard, one pair
    a screen, on a phone's viewport; the votes land with their response times and sizes."""
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys
    from selenium.webdriver.support import expected_conditions as ec
    from selenium.webdriver.support.ui import WebDriverWait

    from photocal.study.app import create_app

    app = create_app(pairs_dir, tmp_path / "e2e.sqlite", TOKEN, seed=1, config=_config())
    port = free_port()
    stop = _serve(app, port)
    browser = chromium(390, 844)
    try:
        wait = WebDriverWait(browser, 20)
        browser.get(f"http://127.0.0.1:{port}/")
        browser.find_element(By.ID, "consent").click()
        browser.find_element(By.ID, "agree").click()
        wait.until(ec.presence_of_element_located((By.ID, "start"))).click()
        wait.until(ec.url_contains("/batch/"))
        store = app.state.store
        batch = browser.current_url.rsplit("/", 1)[1]
        pid = store.batch(batch, store.participant_of(_browser_sid(browser, store)))["participant"]
        items = json.loads(store.batch(batch, pid)["items"])
        for item in items:
            current = wait.until(ec.visibility_of_element_located((By.CSS_SELECTOR, ".current")))
            imgs = current.find_elements(By.TAG_NAME, "img")
            assert len(imgs) == 2 and all(i.is_displayed() for i in imgs)  # one pair a screen
            assert imgs[0].rect["width"] >= 300  # as large as the phone allows
            assert browser.execute_script("return arguments[0].naturalWidth", imgs[0]) == W
            key = Keys.ARROW_LEFT if item["truth_side"] == "A" else Keys.ARROW_RIGHT
            browser.find_element(By.TAG_NAME, "body").send_keys(key)
        assert wait.until(ec.visibility_of_element_located((By.ID, "done")))
        s = store.stats()
        assert s["votes"] == 8 and s["accepted_votes"] == 8 and s["blocked"] == 0
        rows = list(csv.DictReader(io.StringIO(store.export_csv())))
        assert all(int(r["response_ms"]) > 0 and int(r["shown_w"]) >= 300 for r in rows)
        assert all(int(r["screen_w"]) == 390 for r in rows)
    finally:
        stop()


def _serve(app, port):
    """``app`` on uvicorn in a thread, once it listens -> the function that stops it."""
    import uvicorn

    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="error"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    while not server.started:
        time.sleep(0.05)

    def stop():
        server.should_exit = True
        thread.join(timeout=10)

    return stop


def _browser_sid(browser, store):
    import base64

    from itsdangerous import TimestampSigner

    raw = TimestampSigner(store.secret).unsign(browser.get_cookie("photocal_study")["value"])
    return json.loads(base64.b64decode(raw))["sid"]


def test_invite_and_serve_on_the_command_line(pairs_dir, tmp_path, capsys, monkeypatch):
    from photocal.cli import main

    db = tmp_path / "cli.sqlite"
    args = ["--pairs", str(pairs_dir), "--db", str(db), "--batch-size", "8", "--sentinels", "2"]
    assert main(["study", "invite", *args, "--n", "3", "--base-url", "https://s.example/"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0] == "participant,link" and len(lines) == 4
    link = r"inv-\w+,https://s\.example/invite/inv-\w+\.\w{32}"
    assert all(re.fullmatch(link, x) for x in lines[1:])
    # The admin token never comes from the command line; a short or missing one is refused.
    monkeypatch.delenv("PHOTOCAL_ADMIN_TOKEN", raising=False)
    assert main(["study", "serve", *args]) == 2
    assert "--admin-token-file" in capsys.readouterr().err
    (tmp_path / "short").write_text("abc\n")
    assert main(["study", "serve", *args, "--admin-token-file", str(tmp_path / "short")]) == 2
    assert "at least 8 characters" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["study", "serve", *args, "--admin-token", "visible-in-ps"])
