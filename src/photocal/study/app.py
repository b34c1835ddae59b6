"""The study web app: a consent page, a short practice, then batches of forced-choice A/B pairs.

    photocal study serve --pairs PAIRS --db study.sqlite --admin-token-file admin.txt

Each participant belongs to one browser session (a signed cookie). They come in by an
invitation link (``photocal study invite``), by a recruitment platform's redirect carrying its
participant id (``--id-param PROLIFIC_PID``: the id is bound to the session on its first visit
and refused to any other session), or anonymously. A batch holds ``batch_size`` pairs,
``sentinels_per_batch`` of them sentinels (obviously distorted), the ground truth randomly left
or right, one pair per screen (keys ← / → or A / B), the images served under opaque per-batch
ids. Participants choose the image where the object's orientation looks better, told to ignore
colour, texture, shadows and lighting (the paper's instruction). Careless participants are
blocked by their sentinel answers (``photocal.study.store``); their votes are kept, marked
rejected. Each vote records its response time, the screen size and the image's displayed size.
``/admin`` shows the progress and exports the votes (CSV) to whoever gives the admin token
(a login form, or ``Authorization: Bearer``; never in a URL).
"""

import html
import json
import secrets
from pathlib import Path

from ..extras import require
from ..web import AccessLog, BodyLimit, bearer_token, secret_matches
from .store import StudyConfig, StudyError, StudyStore, unsign

__all__ = ["create_app", "StudyStore", "StudyConfig", "INSTRUCTION", "DEFAULT_INFO"]

INSTRUCTION = (
    "In which image does the object's orientation look better? Ignore the colour, "
    "texture, shadows and lighting on or around the object: judge only how it stands "
    "in the scene."
)
DEFAULT_INFO = {
    "title": "Which object looks right?",
    "purpose": "We study how people judge objects inserted into photographs, to measure which "
    "camera errors people notice.",
    "duration": "About 5 minutes a batch; do as many batches as you like.",
    "data": "We keep your answers, how long each took, and your screen's size, under a random "
    "id. No name, e-mail or location is stored.",
    "contact": "The study's organisers.",
}
MAX_BODY = 256_000  # the largest form a participant sends is a few kilobytes

CSS = """
*{box-sizing:border-box}
body{font:17px/1.45 system-ui,sans-serif;margin:0 auto;max-width:1400px;padding:8px 12px;
color:#1b1b1b}
h1{font-size:1.4rem;margin:.4em 0}
.err{color:#a00;font-weight:600}
.pair{margin:12px 0 20px}
.pair .imgs{display:flex;gap:10px}
.pair label{flex:1;text-align:center;cursor:pointer;min-width:0}
.pair img{width:100%;height:auto;border:4px solid #ddd;border-radius:4px;display:block}
input[type=radio]{position:absolute;opacity:0}
input:checked+img{border-color:#2a6}
input:focus-visible+img{outline:3px solid #246}
.side{font-weight:700;font-size:1.1rem}
button{font:inherit;padding:10px 18px;min-height:44px}
progress{width:100%;height:14px}
.js .pair{display:none}.js .pair.current{display:block}
.js #submit{display:none}
.keys{color:#555;font-size:.9rem}
@media (max-width:600px){.pair .imgs{flex-direction:column}}
"""

TRIALS_JS = """
(function(){
  document.documentElement.classList.add('js');
  var form=document.getElementById('batch'); if(!form) return;
  var pairs=[].slice.call(form.querySelectorAll('.pair')), k=0, shown=performance.now();
  var bar=document.getElementById('progress'), count=document.getElementById('count');
  function hidden(name,value){var i=form.elements[name]; if(!i){i=document.createElement('input');
    i.type='hidden'; i.name=name; form.appendChild(i);} i.value=value;}
  hidden('screen_w', screen.width); hidden('screen_h', screen.height);
  function show(n){pairs.forEach(function(p,i){p.classList.toggle('current',i===n);});
    bar.value=n; count.textContent=(n+1)+' of '+pairs.length; shown=performance.now();
    var first=pairs[n].querySelector('input'); if(first) first.focus({preventScroll:true});
    window.scrollTo(0,0);}
  function choose(side){var p=pairs[k], img=p.querySelector('img');
    p.querySelector('input[value='+side+']').checked=true;
    hidden('t'+k, Math.round(performance.now()-shown));
    hidden('w'+k, Math.round(img.getBoundingClientRect().width));
    hidden('h'+k, Math.round(img.getBoundingClientRect().height));
    if(k+1<pairs.length){show(++k);}
    else {bar.value=pairs.length; HTMLFormElement.prototype.submit.call(form);}}
  pairs.forEach(function(p){p.querySelectorAll('input').forEach(function(i){
    i.addEventListener('click',function(e){e.preventDefault(); choose(i.value);});});});
  document.addEventListener('keydown',function(e){
    if(e.key==='ArrowLeft'||e.key==='a'||e.key==='A'){e.preventDefault(); choose('A');}
    if(e.key==='ArrowRight'||e.key==='b'||e.key==='B'){e.preventDefault(); choose('B');}});
  show(0);
})();
"""

PRACTICE_JS = """
document.querySelectorAll('.practice').forEach(function(p){
  p.querySelectorAll('button[data-side]').forEach(function(b){
    b.addEventListener('click',function(){
      var right=b.dataset.side===p.dataset.truth;
      p.querySelector('.feedback').textContent=right?'Right: that object stands as it should.'
        :'Not quite: look again at how the object stands in the other image.';});});});
"""


def _page(title: str, body: str, script: str = "") -> str:
    js = f"<script>{script}</script>" if script else ""
    return (
        "<!doctype html><html lang='en'><head><meta charset='utf-8'>"
        "<meta name='viewport' content='width=device-width, initial-scale=1'>"
        f"<title>{html.escape(title)}</title><style>{CSS}</style></head>"
        f"<body>{body}{js}</body></html>"
    )


def create_app(
    pairs_dir: str | Path,
    db: str | Path,
    admin_token: str,
    seed: int | None = None,
    config: StudyConfig | None = None,
    info: dict | None = None,
    completion_url: str | None = None,
    id_param: str | None = None,
):
    """The FastAPI application for a folder made by ``photocal study pairs``.

    ``info``: the consent page's texts (``title``, ``purpose``, ``duration``, ``data``,
    ``contact``); ``completion_url``: where a finished participant is sent, ``{code}`` replaced
    by their completion code; ``id_param``: the query parameter a recruitment platform's
    participant id arrives in."""
    require("study", "the study web app")
    from fastapi import FastAPI, Request
    from fastapi.responses import FileResponse, HTMLResponse, PlainTextResponse, RedirectResponse
    from starlette.concurrency import run_in_threadpool
    from starlette.middleware.sessions import SessionMiddleware

    pairs_dir = Path(pairs_dir)
    manifest = pairs_dir / "manifest.jsonl"
    if not manifest.exists():
        raise ValueError(
            f"{pairs_dir}: no manifest.jsonl (make the pairs with 'photocal study pairs' first)"
        )
    if not admin_token or len(admin_token) < 8:
        raise ValueError("the admin token must be at least 8 characters")
    pairs = [json.loads(line) for line in manifest.read_text().splitlines() if line.strip()]
    store = StudyStore(db, pairs, config, seed=seed)
    texts = {**DEFAULT_INFO, **(info or {})}
    cfg = store.config
    app = FastAPI(
        title="photocal perception study", docs_url=None, redoc_url=None, openapi_url=None
    )
    app.state.store = store

    def error(exc: StudyError):
        return HTMLResponse(
            _page(
                "Study",
                f"<p class='err' id='error'>{html.escape(str(exc))}</p>"
                "<p><a href='/'>Back to the start</a></p>",
            ),
            status_code=exc.status,
        )

    def session_id(request: Request) -> str:
        sid = request.session.get("sid")
        if not sid:
            sid = request.session["sid"] = secrets.token_urlsafe(18)
        return sid

    def participant(request: Request) -> str | None:
        return store.participant_of(request.session.get("sid"))

    def is_admin(request: Request) -> bool:
        return request.session.get("admin") is True or secret_matches(
            bearer_token(request.headers), admin_token
        )

    @app.get("/", response_class=HTMLResponse)
    def index(request: Request):
        if id_param and request.query_params.get(id_param):
            try:
                pid = request.query_params[id_param].strip()
                if not 1 <= len(pid) <= 64 or not pid.isprintable():
                    raise StudyError(422, "the participant id in the link is not valid")
                store.bind(session_id(request), pid, source="platform")
            except StudyError as exc:
                return error(exc)
            return RedirectResponse("/", status_code=303)  # the id leaves the address bar
        rows = "".join(
            f"<h2>{html.escape(h)}</h2><p>{html.escape(texts[k])}</p>"
            for k, h in (("purpose", "Purpose"), ("duration", "Duration"),
                         ("data", "What we keep"), ("contact", "Contact"))
        )  # fmt: skip
        return _page(
            "Perception study",
            f"<h1>{html.escape(texts['title'])}</h1>{rows}<form method='post' action='/consent'>"
            "<p><label><input type='checkbox' name='consent' value='yes' id='consent' required>"
            " I have read this and agree to take part.</label></p>"
            "<button id='agree'>Continue</button></form>",
        )

    @app.post("/consent")
    async def consent(request: Request):
        form = await request.form()
        if form.get("consent") != "yes":
            return error(StudyError(422, "please tick the box to agree before you start"))
        try:
            await run_in_threadpool(store.bind, session_id(request))
        except StudyError as exc:
            return error(exc)
        return RedirectResponse("/practice", status_code=303)

    @app.get("/invite/{token}")
    def invite(token: str, request: Request):
        pid = unsign(store.secret, token)
        if pid is None:
            return error(StudyError(404, "this invitation link is not valid"))
        try:
            store.bind(session_id(request), pid, source="invite")
        except StudyError as exc:
            return error(exc)
        return RedirectResponse("/", status_code=303)

    @app.get("/practice", response_class=HTMLResponse)
    def practice(request: Request):
        if participant(request) is None:
            return RedirectResponse("/", status_code=303)
        demo = []
        for k, pid in enumerate(store.practice):
            truth = "A" if k % 2 == 0 else "B"
            a, b = ("truth", "distorted") if truth == "A" else ("distorted", "truth")
            demo.append(
                f"<div class='pair practice' data-truth='{truth}'><div class='imgs'>"
                f"<label><img src='/practice-image/{pid}/{a}' alt='image A'>"
                f"<button type='button' data-side='A'>A looks better</button></label>"
                f"<label><img src='/practice-image/{pid}/{b}' alt='image B'>"
                f"<button type='button' data-side='B'>B looks better</button></label></div>"
                "<p class='feedback' aria-live='polite'></p></div>"
            )
        return _page(
            "Practice",
            f"<h1>Practice</h1><p>{html.escape(INSTRUCTION)}</p>"
            "<p>Two examples to try (not recorded). In the study, click an image or press ← / "
            "A for the left one, → / B for the right one.</p>" + "".join(demo) + "<form "
            "method='post' action='/start'><button id='start'>Start the study</button></form>",
            PRACTICE_JS,
        )

    @app.get("/practice-image/{pid}/{which}")
    def practice_image(pid: int, which: str):
        p = store.pairs.get(pid)
        if p is None or pid not in store.practice:
            return PlainTextResponse("no such image", status_code=404)
        if which not in ("truth", "distorted"):
            return PlainTextResponse("no such image", status_code=404)
        return FileResponse(pairs_dir / p[f"{which}_file"], media_type="image/jpeg")

    @app.post("/start")
    def start(request: Request):
        pid = participant(request)
        if pid is None:
            return RedirectResponse("/", status_code=303)
        try:
            batch = store.start_batch(pid)
        except StudyError as exc:
            if exc.status == 410:
                return done_page(pid, str(exc))
            return error(exc)
        return RedirectResponse(f"/batch/{batch}", status_code=303)

    @app.get("/batch/{batch}", response_class=HTMLResponse)
    def show(batch: str, request: Request):
        try:
            row = store.batch(batch, participant(request))
        except StudyError as exc:
            return error(exc)
        if row["submitted"] is not None:
            return error(StudyError(409, "this batch was already submitted"))
        items = json.loads(row["items"])
        parts = [
            f"<h1>{html.escape(INSTRUCTION)}</h1><p class='keys'>Click the better image, or "
            "press ← / A (left) or → / B (right). <span id='count'></span></p>"
            f"<progress id='progress' max='{len(items)}' value='0'></progress>"
            "<form method='post' id='batch'>"
        ]
        for k, item in enumerate(items):
            parts.append(
                f"<div class='pair'><div class='imgs'>"
                f"<label><span class='side'>A</span><input type='radio' name='c{k}' value='A' "
                f"required id='c{k}A'><img src='/img/{item['a']}' alt='image A of pair {k + 1}'>"
                f"</label><label><span class='side'>B</span><input type='radio' name='c{k}' "
                f"value='B' id='c{k}B'><img src='/img/{item['b']}' alt='image B of pair "
                f"{k + 1}'></label></div></div>"
            )
        parts.append("<button id='submit'>Submit</button></form>")
        return _page("Perception study", "".join(parts), TRIALS_JS)

    @app.get("/img/{token}")
    def image(token: str, request: Request):
        try:
            name = store.image(token, participant(request))
        except StudyError:
            return PlainTextResponse("no such image", status_code=404)
        return FileResponse(
            pairs_dir / name, media_type="image/jpeg", headers={"Cache-Control": "no-store"}
        )

    @app.post("/batch/{batch}")
    async def submit(batch: str, request: Request):
        form = await request.form(max_fields=4 * cfg.batch_size + 8)
        answers = {k: str(v)[:40] for k, v in form.items()}
        pid = await run_in_threadpool(participant, request)
        try:
            out = await run_in_threadpool(store.submit, batch, pid, answers)
        except StudyError as exc:
            return error(exc)
        if out["blocked"]:
            return HTMLResponse(
                _page(
                    "Thank you",
                    "<p id='blocked'>Thank you. Too many control pairs were answered wrongly, "
                    "so this session can take no more batches.</p>",
                )
            )
        return HTMLResponse(
            _page(
                "Thank you",
                f"<p id='done'>Thank you: your {out['answers']} answers are saved.</p>"
                "<form method='post' action='/start'><button id='next'>Next batch</button></form>"
                "<form method='post' action='/finish'>"
                "<button id='finish'>Finish</button></form>",
            )
        )

    def done_page(pid: str, message: str = ""):
        code = store.finish(pid)
        link = ""
        if completion_url:
            url = html.escape(completion_url.replace("{code}", code))
            link = f"<p><a id='complete' href='{url}'>Return to the recruitment site</a></p>"
        return HTMLResponse(
            _page(
                "Thank you",
                f"<p>{html.escape(message)}</p><p>Thank you for taking part. Your completion code:"
                f" <strong id='code'>{code}</strong></p>{link}",
            )
        )

    @app.post("/finish")
    def finish(request: Request):
        pid = participant(request)
        if pid is None:
            return RedirectResponse("/", status_code=303)
        return done_page(pid)

    @app.get("/admin", response_class=HTMLResponse)
    def admin(request: Request):
        if not is_admin(request):
            return HTMLResponse(
                _page(
                    "Study admin",
                    "<h1>Study admin</h1><form method='post' action='/admin/login'><label>Admin "
                    "token <input type='password' name='token' id='token' "
                    "autocomplete='off'></label> <button id='login'>Log in</button></form>",
                ),
                status_code=401,
            )
        rows = "".join(
            f"<tr><td>{k}</td><td id='{k}'>{v}</td></tr>" for k, v in store.stats().items()
        )
        return _page(
            "Study admin",
            f"<h1>Study progress</h1><table>{rows}</table>"
            "<p><a href='/admin/export.csv'>Export votes (CSV)</a></p>",
        )

    @app.post("/admin/login")
    async def login(request: Request):
        form = await request.form()
        if not secret_matches(str(form.get("token", "")), admin_token):
            return HTMLResponse(_page("Study admin", "<p class='err'>wrong token</p>"), 401)
        request.session["admin"] = True
        return RedirectResponse("/admin", status_code=303)

    @app.get("/admin/export.csv")
    def export(request: Request):
        if not is_admin(request):
            return PlainTextResponse("admin token required", status_code=401)
        return PlainTextResponse(store.export_csv(), media_type="text/csv")

    app.add_middleware(
        SessionMiddleware, secret_key=store.secret, session_cookie="photocal_study",
        same_site="strict", https_only=False, max_age=60 * 60 * 24 * 30,
    )  # fmt: skip
    app.add_middleware(BodyLimit, max_bytes=MAX_BODY)
    app.add_middleware(AccessLog)
    return app
