"""Write the static viewer site: index.html (gallery + filters) and one page per grasp.

Everything the pages need ships in the folder (plotly.js is copied from the installed plotly
package), so the site opens from disk with no network: `file://.../site/index.html`.

    site/index.html               gallery per object and hand, filters (source, hand, category, success, level)
    site/grasps/<id>.html         one grasp: 3D view, pictures, instruction / conversation, contacts, metrics
    site/objects/<object>.js      the object's mesh traces, shared by its grasp pages
    site/img/<id>_thumb.png, <id>_views.png   shaded renders (matplotlib pictures when no renderer)
    site/img/<id>_trial.gif       with --animate N: the trial of N grasps (failures first), re-simulated
    site/assets/                  plotly.min.js, style.css, gallery.js
"""
from __future__ import annotations

import html
import json
import re
import shutil
from pathlib import Path

import numpy as np

from PIL import Image
from tqdm import tqdm

from .. import plots
from ...grasp import Grasp
from ...hands import get_hand
from ...objects import load_asset
from . import figure
from .entries import Entry

THUMB = (240, 240)  # gallery thumbnails, px
LEVELS = ("low", "mid", "high")

CSS = """
body { font-family: system-ui, sans-serif; margin: 0; background: #f4f4f4; color: #222; }
header { background: #2b3440; color: #fff; padding: 10px 18px; }
header a { color: #cfe3ff; }
main { padding: 12px 18px; }
.filters { display: flex; gap: 14px; flex-wrap: wrap; align-items: center; margin: 8px 0 14px; }
.filters label { font-size: 14px; white-space: nowrap; }
.group { background: #fff; border-radius: 6px; padding: 8px 12px; margin-bottom: 12px; }
.group h2 { font-size: 16px; margin: 4px 0 8px; }
.cards { display: flex; flex-wrap: wrap; gap: 10px; }
.card { width: 240px; text-decoration: none; color: inherit; border: 1px solid #ddd; border-radius: 5px;
        overflow: hidden; background: #fafafa; }
.card img { width: 240px; height: 240px; display: block; }
.card .meta { padding: 4px 6px; font-size: 12px; }
.card .line { white-space: nowrap; overflow: hidden; text-overflow: ellipsis; }  /* labels stay on one line */
.ok { color: #187a2f; font-weight: 600; } .fail { color: #b02020; font-weight: 600; }
.badge, .judged { white-space: nowrap; }
.judged { color: #555; font-size: 0.8em; font-weight: normal; }
.who { color: #555; }
.note { color: #b02020; }
.instr { color: #444; max-height: 3.6em; overflow: hidden; }
.why { color: #b02020; font-size: 11px; }
table.metrics td { padding: 1px 10px 1px 0; font-size: 14px; }
.layout { display: flex; gap: 18px; flex-wrap: wrap; }
#plot { width: 640px; height: 520px; background: #f7f7f7; border: 1px solid #ddd; }
.info { max-width: 560px; }
.turn { padding: 5px 8px; border-radius: 6px; margin: 4px 0; font-size: 14px; white-space: pre-wrap; }
.human { background: #e8f0fe; } .gpt { background: #eef7ea; }
img.views { max-width: 100%; margin-top: 12px; border: 1px solid #ddd; }
img.trial { border: 1px solid #ddd; }
.summary td, .summary th { padding: 2px 10px; text-align: left; font-size: 14px; }
"""

GALLERY_JS = """
(function () {
  var keys = ['source', 'hand', 'category', 'success', 'level'];
  function apply() {
    var want = {};
    keys.forEach(function (k) { var s = document.getElementById('f-' + k); if (s && s.value) want[k] = s.value; });
    var shown = 0;
    document.querySelectorAll('.card').forEach(function (c) {
      var ok = Object.keys(want).every(function (k) { return c.dataset[k] === want[k]; });
      c.hidden = !ok; if (ok) shown += 1;
    });
    document.querySelectorAll('.group').forEach(function (g) {
      g.hidden = !g.querySelector('.card:not([hidden])');
    });
    document.getElementById('shown').textContent = shown;
    document.body.dataset.shown = shown;
    var h = Object.keys(want).map(function (k) { return k + '=' + encodeURIComponent(want[k]); }).join('&');
    history.replaceState(null, '', h ? '#' + h : location.pathname);
  }
  function fromHash() {
    location.hash.replace(/^#/, '').split('&').forEach(function (kv) {
      var p = kv.split('='), s = document.getElementById('f-' + p[0]);
      if (s && p.length === 2) s.value = decodeURIComponent(p[1]);
    });
  }
  keys.forEach(function (k) { var s = document.getElementById('f-' + k); if (s) s.addEventListener('change', apply); });
  fromHash();
  apply();
})();
"""

# First script of every page: collect JavaScript errors (also failed script loads) into the page,
# where a headless browser's --dump-dom (and a person) can read them.
ERRORS_JS = """<script>
window.MG_ERRORS = [];
window.addEventListener('error', function (e) {
  MG_ERRORS.push(e.message || ('failed to load ' + ((e.target && (e.target.src || e.target.href)) || '?')));
}, true);
window.addEventListener('unhandledrejection', function (e) { MG_ERRORS.push(String(e.reason)); });
</script>"""

PLOT_JS = """<script>
(function () {
  var el = document.getElementById('plot');
  function done() { document.body.dataset.errors = JSON.stringify(window.MG_ERRORS); }
  try {
    var traces = (window.MG_OBJECTS[%(object)s] || []).concat(%(hand)s);
    Plotly.newPlot(el, traces, %(layout)s, {displaylogo: false, responsive: true}).then(function (gd) {
      el.dataset.meshes = gd._fullData.filter(function (t) { return t.type === 'mesh3d' && t.visible === true; }).length;
      var scene = gd._fullLayout.scene._scene;
      el.dataset.glObjects = scene && scene.glplot ? scene.glplot.objects.length : 0;
      document.body.dataset.ready = '1';
      done();
    }, function (e) { MG_ERRORS.push(String(e)); done(); });
  } catch (e) { MG_ERRORS.push(String(e)); done(); }
})();
</script>"""


def safe_name(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", s).strip("_") or "x"


def page_name(e: Entry) -> str:
    """File name stem of an entry's page and pictures (unique across sources)."""
    return safe_name(f"{e.source}__{e.id}")


def _js(value) -> str:
    """JSON for inside a <script> element ("</" escaped, so no string can close the element)."""
    return json.dumps(value, separators=(",", ":")).replace("</", "<\\/")


def _e(s) -> str:
    return html.escape(str(s), quote=True)


def shown_success(e: Entry) -> bool | None:
    """The verdict the pages show: the viewer's own re-simulation when there is one, else the stored one."""
    return e.resim_success if e.resim_success is not None else e.success


def _success_key(e: Entry) -> str:
    ok = shown_success(e)
    return "unknown" if ok is None else ("true" if ok else "false")


def stored_label(e: Entry) -> str:
    """Where the stored verdict comes from, in words (a page says which verdict its badge is)."""
    return f"stored verdict (judged on {e.judged_on or 'an unrecorded machine'})"


def _mark(ok: bool | None) -> str:
    if ok is None:
        return "<span>not judged</span>"
    return '<span class="ok">&#10003; success</span>' if ok else '<span class="fail">&#10007; failed</span>'


def _badge(e: Entry, short: bool = False) -> str:
    """The shown verdict, labelled: "re-simulated here", or the stored verdict and its machine
    (`short`: one word, for a card; the full label is its tooltip)."""
    if e.resim_success is not None:
        label = "re-simulated here"
    else:
        label = "stored" if short else stored_label(e)
    return f'<span class="badge">{_mark(shown_success(e))} <span class="judged">{_e(label)}</span></span>'


def _verdicts(e: Entry) -> str:
    """Both verdicts of a grasp page, each saying where it was judged."""
    stored = "" if e.success is None else ("success" if e.success else "failed" + (f": {e.failure}" if e.failure else ""))
    label = stored_label(e)
    out = f'<p><b>{_e(label[0].upper() + label[1:])}</b>: {_e(stored or "not judged")}</p>'
    if e.resim_success is not None:
        out += f'<p><b>Re-simulated here</b> (the default protocol, this machine): {_e(e.resim_outcome)}</p>'
        if e.success is not None and e.resim_success != e.success:
            out += ('<p class="note">The two verdicts differ: the badge shows the re-simulation; the stored one was '
                    'judged elsewhere (another machine, protocol or object geometry).</p>')
    return out


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _page(title: str, body: str, depth: int, scripts: str = "") -> str:
    up = "../" * depth
    return (f"<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>{_e(title)}</title>\n"
            f"{ERRORS_JS}\n<link rel=\"stylesheet\" href=\"{up}assets/style.css\">\n{scripts}</head>\n"
            f"<body>\n{body}\n</body></html>\n")


# --- pictures and data -----------------------------------------------------------------------------
def write_pictures(e: Entry, asset, img_dir: Path) -> None:
    spec = get_hand(e.hand)
    g = Grasp.from_vector(spec, e.grasp)
    name = page_name(e)
    rgb = plots.render_grasp_rgb(spec, g, None, asset=asset, size=THUMB, labels=False)
    im = Image.fromarray(rgb)
    if im.size != THUMB:  # the matplotlib fallback has its own size
        im.thumbnail(THUMB)
    im.save(img_dir / f"{name}_thumb.png")
    plots.save_grasp_png(spec, g, None, img_dir / f"{name}_views.png",
                       title=f"{spec.title} on {e.object_id}", asset=asset)


def write_animation(e: Entry, asset, img_dir: Path, envs: dict) -> str:
    """Re-simulate the grasp (default protocol, recorded) and write <name>_trial.gif; returns the
    re-simulated outcome in words, also kept on the entry (it may differ from the stored verdict:
    another machine, protocol or object geometry judged that one)."""
    from ..animation import save_trial_gif
    from ...envs.grasp_env import MultiGraspEnv

    if e.hand not in envs:
        envs[e.hand] = MultiGraspEnv(hand=e.hand, objects=[e.object_id], record=True, metrics=None)
    env = envs[e.hand]
    env.reset(seed=0, options={"object": e.object_id})
    _, reward, _, _, info = env.step(np.asarray(e.grasp, dtype=np.float32))
    outcome = "success" if reward else f"failed: {info['failure']}"
    e.resim_success, e.resim_outcome = bool(reward), outcome
    save_trial_gif(env.spec_hand, asset, env.last_trajectory, img_dir / f"{page_name(e)}_trial.gif",
                   result=outcome, size=(360, 360), max_frames=45)
    return outcome


def write_object_js(asset, obj_dir: Path) -> int:
    """objects/<id>.js; returns the number of mesh traces it holds."""
    traces = figure.object_traces(asset)
    js = (f"window.MG_OBJECTS = window.MG_OBJECTS || {{}};\n"
          f"window.MG_OBJECTS[{_js(asset.object_id)}] = {_js(traces)};\n")
    (obj_dir / f"{safe_name(asset.object_id)}.js").write_text(js)
    return len(traces)


# --- pages -------------------------------------------------------------------------------------------
def grasp_page(e: Entry, asset, n_object_meshes: int, prev: Entry | None, nxt: Entry | None,
               trial: str | None = None) -> str:
    spec = get_hand(e.hand)
    g = Grasp.from_vector(spec, e.grasp)
    hand = figure.grasp_traces(spec, g, asset)
    n_meshes = n_object_meshes + sum(t["type"] == "mesh3d" for t in hand)
    name = page_name(e)
    nav = ['<a href="../index.html">gallery</a>']
    if prev is not None:
        nav.append(f'<a href="{page_name(prev)}.html">&larr; previous</a>')
    if nxt is not None:
        nav.append(f'<a href="{page_name(nxt)}.html">next &rarr;</a>')
    rows = [("hand", spec.title), ("object", f"{e.object_id} ({e.category})"),
            ("agent", e.agent) if e.agent else ("source", e.source)]
    rows += [(k, _fmt(v)) for k, v in e.metrics.items()]
    table = "".join(f"<tr><td>{_e(k)}</td><td>{_e(v)}</td></tr>" for k, v in rows)
    convs = ""
    for turns in e.conversations:
        convs += "<div class=\"conv\">" + "".join(
            f'<div class="turn {"human" if t["from"] == "human" else "gpt"}"><b>{_e(t["from"])}:</b> '
            f'{_e(t["value"].replace("<point>", "").strip())}</div>' for t in turns) + "</div><hr>"
    body = f"""<header>{' | '.join(nav)}</header>
<main>
<h1 style="font-size:20px">{_e(spec.title)} on {_e(e.object_id)} &nbsp; {_badge(e)}</h1>
<div class="layout">
<div id="plot" data-expected-meshes="{n_meshes}"></div>
<div class="info">
<p><b>Instruction</b> ({_e(e.level or 'no level')}): {_e(e.instruction or '-')}</p>
<p><b>Contacts</b>: {_e(e.contact_text or '-')}</p>
{_verdicts(e)}
<table class="metrics">{table}</table>
<h3 style="font-size:15px">Conversation{'s' if len(e.conversations) > 1 else ''}</h3>
{convs or '<p>-</p>'}
<details><summary>grasp vector ({len(e.grasp)} values)</summary><code>{_e(' '.join(f'{x:.5f}' for x in e.grasp))}</code></details>
</div></div>
<img class="views" src="../img/{name}_views.png" alt="three shaded views of the grasp">
{_trial_html(name, trial)}
</main>
""" + PLOT_JS % {"object": _js(e.object_id), "hand": _js(hand), "layout": _js(figure.LAYOUT)}
    scripts = (f'<script src="../assets/plotly.min.js"></script>\n'
               f'<script src="../objects/{safe_name(e.object_id)}.js"></script>\n')
    return _page(f"{e.id}: {spec.title} on {e.object_id}", body, 1, scripts)


def _trial_html(name: str, trial: str | None) -> str:
    if trial is None:
        return ""
    return (f'<h3 style="font-size:15px">The trial, re-simulated with the default protocol: {_e(trial)}</h3>'
            f'<img class="trial" src="../img/{name}_trial.gif" alt="animation of the physical trial">')


def _select(key: str, values: list[str]) -> str:
    opts = "".join(f'<option value="{_e(v)}">{_e(v)}</option>' for v in values)
    return f'<label>{key} <select id="f-{key}"><option value="">all</option>{opts}</select></label>'


def _summary(entries: list[Entry]) -> str:
    """Grasps shown per source and hand, their stored success rate and, for those the viewer
    re-simulated, how many held here."""
    rows = {}
    for e in entries:
        r = rows.setdefault((e.source, e.hand), [0, 0, 0, 0])
        r[0] += 1
        r[1] += bool(e.success)
        if e.resim_success is not None:
            r[2] += 1
            r[3] += e.resim_success
    resim = any(r[2] for r in rows.values())
    body = "".join(f"<tr><td>{_e(s)}</td><td>{_e(h)}</td><td>{n}</td><td>{k / n:.0%}</td>"
                   + (f"<td>{kr} of {nr}</td>" if resim and nr else "<td>-</td>" if resim else "") + "</tr>"
                   for (s, h), (n, k, nr, kr) in sorted(rows.items()))
    head = "<th>source</th><th>hand</th><th>grasps shown</th><th>success (stored verdict)</th>"
    head += "<th>re-simulated here: held</th>" if resim else ""
    return f'<table class="summary"><tr>{head}</tr>{body}</table>'


def _who(e: Entry) -> str:
    """Whose grasp a card shows: the agent of a record, the dataset (and generator) of a dataset grasp."""
    if e.agent:
        return f"agent: {e.agent}"
    gen = e.metrics.get("generator")
    return f"dataset: {e.source}" + (f" ({gen})" if gen else "")


def _card_verdict(e: Entry) -> str:
    """The card's verdict in full words (its tooltip)."""
    if e.resim_success is not None:
        return f"re-simulated here: {e.resim_outcome}"
    return f"{stored_label(e)}: " + ("not judged" if e.success is None else "success" if e.success else "failed")


def _card_failure(e: Entry) -> str:
    """The failure under the shown verdict: the re-simulation's, else the stored one's."""
    if e.resim_success is not None:
        return e.resim_outcome.removeprefix("failed: ") if not e.resim_success else ""
    return e.failure


def index_page(entries: list[Entry], sources: list[str]) -> str:
    values = {
        "source": sorted({e.source for e in entries}), "hand": sorted({e.hand for e in entries}),
        "category": sorted({e.category for e in entries}), "success": ["true", "false"],
        "level": [lv for lv in LEVELS if any(e.level == lv for e in entries)],
    }
    groups: dict[tuple, list[Entry]] = {}
    for e in entries:
        groups.setdefault((e.object_id, e.hand, e.source), []).append(e)
    sections = []
    for (obj, hand, source), es in sorted(groups.items()):
        cards = "".join(
            f'<a class="card" href="grasps/{page_name(e)}.html" data-source="{_e(e.source)}" data-hand="{_e(e.hand)}" '
            f'data-category="{_e(e.category)}" data-success="{_success_key(e)}" data-level="{_e(e.level)}">'
            f'<img src="img/{page_name(e)}_thumb.png" loading="lazy" alt="{_e(e.id)}">'
            f'<div class="meta"><div class="line" title="{_e(_card_verdict(e))}">{_badge(e, short=True)}{" &middot; " + _e(e.level) if e.level else ""}</div>'
            f'<div class="line who">{_e(_who(e))}</div>'
            f'<div class="instr">{_e(e.instruction or e.contact_text)}</div>'
            + (f'<div class="why">{_e(_card_failure(e))}</div>' if _card_failure(e) else "") + '</div></a>'
            for e in es)
        sections.append(f'<section class="group"><h2>{_e(obj)} ({_e(es[0].category)}) &middot; '
                        f'{_e(get_hand(hand).title)} &middot; {_e(source)} &middot; {len(es)}</h2>'
                        f'<div class="cards">{cards}</div></section>')
    filters = "".join(_select(k, v) for k, v in values.items())
    body = f"""<header><b>mg_env grasp viewer</b> &middot; {_e(', '.join(sources))}</header>
<main>
{_summary(entries)}
<div class="filters">{filters} <span><span id="shown">{len(entries)}</span> of {len(entries)} grasps</span></div>
{''.join(sections)}
</main>
<script src="assets/gallery.js"></script>
<script>document.body.dataset.errors = JSON.stringify(window.MG_ERRORS); document.body.dataset.ready = '1';</script>"""
    return _page("mg_env grasp viewer", body, 0)


def plotly_js() -> Path:
    """plotly.min.js of the installed plotly package (shipped with the site: no CDN)."""
    import plotly

    p = Path(plotly.__file__).parent / "package_data" / "plotly.min.js"
    if not p.exists():
        raise FileNotFoundError(f"{p} is missing: the installed plotly package has no plotly.min.js")
    return p


def write_site(entries: list[Entry], out: str | Path, sources: list[str], progress: bool = True,
               animate: int = 0) -> Path:
    """Write the site for `entries` into `out`; returns the path of index.html. The first `animate`
    entries, failures first, also get an animation of their trial, re-simulated."""
    out = Path(out)
    for sub in ("assets", "grasps", "objects", "img"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    shutil.copyfile(plotly_js(), out / "assets" / "plotly.min.js")
    (out / "assets" / "style.css").write_text(CSS)
    (out / "assets" / "gallery.js").write_text(GALLERY_JS)
    n_obj_meshes, envs = {}, {}
    animated = {id(e) for e in sorted(entries, key=lambda e: e.success is not False)[:animate]}
    for k, e in enumerate(tqdm(entries, desc="viewer", unit="grasp", disable=not progress)):
        asset = load_asset(e.object_id)
        e.category = e.category or asset.category
        if not e.contact_text:
            from ...metrics import contact_record, contact_text_detailed

            e.contact_text = contact_text_detailed(contact_record(e.hand, e.grasp, asset))
        if e.object_id not in n_obj_meshes:
            n_obj_meshes[e.object_id] = write_object_js(asset, out / "objects")
        write_pictures(e, asset, out / "img")
        trial = write_animation(e, asset, out / "img", envs) if id(e) in animated else None
        page = grasp_page(e, asset, n_obj_meshes[e.object_id], entries[k - 1] if k else None,
                          entries[k + 1] if k + 1 < len(entries) else None, trial)
        (out / "grasps" / f"{page_name(e)}.html").write_text(page)
    (out / "index.html").write_text(index_page(entries, sources))
    return out / "index.html"
