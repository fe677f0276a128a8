"""The documentation runs as written: every ```sh and ```python block of README.md and
of every page under docs/ (subfolders included; tests/mdblocks.py reads them) is run
against a small synthetic store, made once per test run the way the docs say
(`e2t synth`, 6 sessions, seed 0, but 6 s each; `e2t convert`), and
docs/reference/cli.md is what the parser gives.

Placeholders are bound, nothing else is changed: each file's blocks run in a folder of
their own where ``STORE``, ``DST``, ``store``, ``emg2tendon.zarr`` and ``docst`` are a
copy of the store, ``SRC``, ``src`` and ``path/to/emg2pose`` the synthetic dataset,
``OUT`` a new folder, ``SESSION`` a session of the store, ``https://host/`` a local HTTP
server of that folder (byte ranges honoured), ``/tmp/`` a folder inside it, and
``emg2tendon.pt``, ``tendon2pose.pt``, ``tendon.pt`` untrained small models of those
tasks. Tiny settings (stated here, the same for every block): training runs 2 steps of
600-sample windows (validation 1,000) in batches of 2 (`e2t train`; `train.fit`: of 32,
so that each step is an epoch, validated), the CLDM's stages 1 step each,
evaluation windows are 1,000 samples, renders 2 frames a second of 80x60 pictures,
syntheses 2 sessions of 1 s, conversions 1 session (`--limit 1`), benchmarks `--quick`
with TDS-small and 1 step; `<!-- tiny: ... -->` notes in the Markdown say what else.
Blocks marked ``<!-- not-run: reason -->`` are not run (the reason is required).

The pages also keep a few rules, checked here without building the site (`make docs`
builds it with mkdocs in strict mode, which checks its links again): no scratch paths
(``/tmp/...``) on any page; no issue or commit numbers on the user pages (README.md and
docs/, the design notes in docs/notes/ excepted); every relative link resolves to a
file, and every ``#anchor`` into a page to one of its headings; every public name of
the packages the API reference shows has a docstring, and the reference shows them all.
"""

from __future__ import annotations

import functools
import http.server
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from conftest import RangeHandler
import mdblocks

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
NOTES = ROOT / "docs" / "notes"
CLI_DOC = ROOT / "docs" / "reference" / "cli.md"
STORE_ALIASES = ("STORE", "DST", "store", "emg2tendon.zarr", "docst")
SOURCE_ALIASES = ("SRC", "src", "path/to/emg2pose")
SECONDS = 6.0

TINY_FLAGS = {  # appended to each e2t command (argparse: the last value of a flag wins)
    "synth": ["--sessions", "2", "--seconds", "1", "--quiet"],
    "convert": ["--limit", "1", "--quiet"],
    "train": ["--max-steps", "2", "--window", "600", "--val-window", "1000", "--batch-size", "2", "--quiet", "--accelerator", "cpu"],
    "evaluate": ["--window", "1000"],
    "benchmark": ["--quick", "--networks", "tds-small", "--max-steps", "1", "--quiet"],
    "render": ["--seconds", "0.5", "--fps", "2", "--width", "80", "--height", "60", "--quiet"],
}


def _blocks():
    return [(path, b) for path in DOCS for b in mdblocks.blocks(path)]


def _doc_id(path: Path) -> str:
    return path.relative_to(ROOT).as_posix()


# ---------------------------------------------------------------------------
# the data the docs' placeholders name


@pytest.fixture(scope="session")
def doc_data(tmp_path_factory):
    """The synthetic dataset and its store, as the docs' own commands make them."""
    from e2t.convert.driver import convert
    from e2t.source.synth import synthesize

    base = tmp_path_factory.mktemp("docs")
    synthesize(base / "src", sessions=6, seconds=SECONDS, seed=0, progress=False)
    assert convert(base / "src", base / "store.zarr", workers=2, progress=False).failed == 0
    models = base / "models"
    models.mkdir()
    try:
        from e2t.learn import tasks
        from e2t.learn.checkpoint import save
        from e2t.models import build

        for name, t in (("emg2tendon", "emg2tendon"), ("tendon", "emg2tendon"), ("tendon2pose", "tendon2pose")):
            save(build("tds-small", tasks.task(t)), models / f"{name}.pt", t)
    except ImportError:
        pass  # no PyTorch: the blocks that need it skip
    return base


@pytest.fixture
def workdir(doc_data, tmp_path, monkeypatch):
    """A folder of one file's blocks, its placeholders bound (the module docstring)."""
    w = tmp_path / "w"
    w.mkdir()
    shutil.copytree(doc_data / "store.zarr", w / "store.zarr")
    for alias in STORE_ALIASES:
        if not (w / alias).exists():
            (w / alias).symlink_to(w / "store.zarr", target_is_directory=True)
    shutil.copytree(doc_data / "src", w / "source")
    for alias in SOURCE_ALIASES:
        (w / alias).parent.mkdir(parents=True, exist_ok=True)
        (w / alias).symlink_to(w / "source", target_is_directory=True)
    for pt in (doc_data / "models").glob("*.pt"):
        shutil.copy(pt, w / pt.name)
    (w / "tmp").mkdir()
    monkeypatch.chdir(w)
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(RangeHandler, directory=str(w)))
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield w, f"http://127.0.0.1:{server.server_address[1]}/"
    server.shutdown()
    server.server_close()


def _session(w: Path) -> str:
    from e2t.store import open_store

    return open_store(w / "store.zarr").sessions()[0]


def _bind(text: str, w: Path, url: str) -> str:
    text = text.replace("https://host/", url)
    return re.sub(r"(?<![\w./])/tmp/", str(w / "tmp") + "/", text)


# ---------------------------------------------------------------------------
# running a block


def _tiny_python(monkeypatch):
    """The tiny settings for python blocks: the library's slow entry points wrapped."""
    try:
        from e2t.learn import evaluate, fit as fitting
    except ImportError:
        return
    fit = fitting.fit

    @functools.wraps(fit)
    def tiny_fit(*a, **kw):
        kw.update(max_steps=2, window=600, val_window=1000, batch_size=32, progress=False, accelerator="cpu")  # an epoch a step: validated, a best.ckpt
        return fit(*a, **kw)

    monkeypatch.setattr(fitting, "fit", tiny_fit)
    for mod, fn in ((evaluate, "evaluate"), (evaluate, "score")):
        orig = getattr(mod, fn)

        def small_window(*a, _orig=orig, **kw):
            kw["window"] = 1000
            return _orig(*a, **kw)

        monkeypatch.setattr(mod, fn, small_window)
    try:
        from e2t.learn import sim_eval

        orig_sim = sim_eval.evaluate_simulated

        def small_sim(*a, **kw):
            kw.update(window=1000, progress=False)
            return orig_sim(*a, **kw)

        monkeypatch.setattr(sim_eval, "evaluate_simulated", small_sim)
    except ImportError:
        pass
    try:
        from e2t.learn import cldm_stages
    except ImportError:  # no diffusers: no CLDM
        pass
    else:
        orig_stages = cldm_stages.fit_stages

        def tiny_stages(store, task_name, out_dir, network="cldm", **kw):
            kw.update(ae_steps=1, diffusion_steps=1, batch_size=2, val_windows=2, progress=False)
            return orig_stages(store, task_name, out_dir, "cldm-small", **kw)

        monkeypatch.setattr(cldm_stages, "fit_stages", tiny_stages)
    from e2t.pictures import render

    traj = render.render_trajectory

    def tiny_render(*a, **kw):
        kw.update(fps=2, width=80, height=60, progress=False)
        return traj(*a, **kw)

    monkeypatch.setattr(render, "render_trajectory", tiny_render)


def _needs(code: str) -> None:
    """Skip (saying why) a file whose blocks need the models extra when it is missing."""
    if re.search(r"\bimport torch\b|\bfrom torch\b|e2t\.learn|e2t\.stream|from e2t\.learn import|\be2t (train|evaluate|benchmark|stream|export)\b|\bcldm\b", code):
        for mod in ("torch", "lightning"):
            pytest.importorskip(mod, reason=f"these blocks need {mod} (the models extra)")
    if re.search(r"\be2t view\b|--view\b", code):
        pytest.importorskip("rerun", reason="these blocks need rerun-sdk (the view extra)")


def _run_sh(block: mdblocks.Block, w: Path, url: str) -> None:
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}", "MPLBACKEND": "Agg"}
    session = _session(w)
    for cmd in mdblocks.sh_commands(block):
        cmd = _bind(cmd, w, url)
        cmd = re.sub(r"\bSESSION\b", session, cmd)
        words = cmd.split()
        if words[:1] == ["e2t"] and len(words) > 1 and words[1] in TINY_FLAGS:
            cmd += " " + " ".join(TINY_FLAGS[words[1]])
        t0 = time.perf_counter()
        r = subprocess.run(["bash", "-c", cmd], cwd=w, env=env, capture_output=True, text=True, timeout=600)
        print(f"{block.where}: {time.perf_counter() - t0:.1f} s: {cmd}")
        assert r.returncode == 0, f"{block.where}: `{cmd}` exited {r.returncode}:\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}"


def _run_python(block: mdblocks.Block, ns: dict, w: Path, url: str) -> None:
    code = _bind(block.test_code, w, url)
    if block.script:  # as a user saving it would run it: a process of its own
        script = w / f"block_{block.line}.py"
        script.write_text(code)
        r = subprocess.run([sys.executable, str(script)], cwd=w, capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, f"{block.where}: the script exited {r.returncode}:\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}"
        return
    t0 = time.perf_counter()
    exec(compile(code, f"{block.path}:{block.line}", "exec"), ns)
    print(f"{block.where}: {time.perf_counter() - t0:.1f} s (python)")


def _runnable(path: Path) -> list[mdblocks.Block]:
    return [b for b in mdblocks.blocks(path) if b.runnable]


# ---------------------------------------------------------------------------
# the tests


def test_every_block_is_read_and_says_why_when_not_run():
    """Every fence is closed and every not-run note has a reason (mdblocks raises
    otherwise); runnable blocks exist in README.md and the docs."""
    blocks = _blocks()
    runnable = [b for _, b in blocks if b.runnable]
    assert len(runnable) >= 20
    for _, b in blocks:
        if b.lang in mdblocks.RUNNABLE and b.not_run is not None:
            assert len(b.not_run) > 8, f"{b.where}: say why it is not run"


def test_block_reader_on_a_sample(tmp_path):
    md = tmp_path / "x.md"
    md.write_text(
        'Text.\n\n```sh\ne2t info DST   # comment\ne2t convert SRC DST [--workers N] \\\n  --quiet\n```\n\n'
        '<!-- not-run "gpu": needs a GPU -->\n```sh\ne2t info DST\nbash gpu.sh\n```\n\n'
        '<!-- not-run: a sketch -->\n```python\nx = 1\n```\n\n'
        '<!-- tiny: "range(10)" -> "range(1)" -->\n```python\nfor i in range(10): pass\n```\n\n'
        "```\nlisting\n```\n"
    )  # fmt: skip
    bs = mdblocks.blocks(md)
    assert [(b.lang, b.line, b.runnable) for b in bs] == [("sh", 3, True), ("sh", 10, True), ("python", 16, False), ("python", 21, True), ("", 25, False)]
    assert mdblocks.sh_commands(bs[0]) == ["e2t info DST", "e2t convert SRC DST --quiet"]
    assert mdblocks.sh_commands(bs[1]) == ["e2t info DST"] and bs[1].skip_reason == "needs a GPU"
    assert bs[2].not_run == "a sketch" and bs[3].test_code == "for i in range(1): pass\n"
    md.write_text("<!-- not-run -->\n```sh\ne2t info DST\n```\n")
    with pytest.raises(mdblocks.MarkdownError, match="reason"):
        mdblocks.blocks(md)
    md.write_text('<!-- not-run "nothing": why -->\n```sh\ne2t info DST\n```\n')
    with pytest.raises(mdblocks.MarkdownError, match="nothing"):
        mdblocks.blocks(md)
    md.write_text("```sh\ne2t info DST\n")
    with pytest.raises(mdblocks.MarkdownError, match="never closed"):
        mdblocks.blocks(md)


@pytest.mark.parametrize("path", [p for p in DOCS if _runnable(p)], ids=_doc_id)
def test_doc_blocks_run(path, workdir, monkeypatch):
    """Each runnable block of the file runs and succeeds (python blocks of a file share
    one namespace, in order)."""
    w, url = workdir
    blocks = _runnable(path)
    _needs("\n".join(b.code for b in blocks))
    _tiny_python(monkeypatch)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    ns: dict = {"__name__": "__doc_block__"}
    for b in blocks:
        if b.kind == "sh":
            _run_sh(b, w, url)
        else:
            _run_python(b, ns, w, url)


def test_cli_reference_is_current():
    """docs/reference/cli.md is what bench/tools/cli_doc.py makes of the parser
    (regenerate it after adding a flag), and it names every flag of every command. It is
    written with the models extra installed: without it `--network` lists no CLDM, so the
    check skips."""
    from e2t.models import cldm_available

    if not cldm_available():
        pytest.skip("docs/reference/cli.md lists the CLDM networks, which need the models extra (torch, diffusers)")
    sys.path.insert(0, str(ROOT / "bench" / "tools"))
    try:
        import cli_doc
    finally:
        sys.path.pop(0)
    diff = cli_doc.stale()
    assert cli_doc.DOC == CLI_DOC
    assert diff is None, f"docs/reference/cli.md is stale: run .venv/bin/python bench/tools/cli_doc.py\n{diff[:3000]}"
    import argparse

    from e2t.cli import build_parser

    text = CLI_DOC.read_text()
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    for name, p in sub.choices.items():
        assert f"## e2t {name}" in text
        for a in p._actions:
            for flag in a.option_strings:
                if flag not in ("-h", "--help"):
                    assert f"`{flag}`" in text, f"e2t {name} {flag} is not in docs/reference/cli.md"


def test_every_picture_has_the_command_that_makes_it():
    """Each picture in README.md and docs/ is one of bench/docs_figures.py's, and the
    command printed beside it in docs/pictures.md is the one that script runs (so
    rerunning the script says which pictures are stale)."""
    sys.path.insert(0, str(ROOT / "bench"))
    try:
        import docs_figures
    finally:
        sys.path.pop(0)
    shown = set()
    for path in DOCS:
        shown |= {Path(m).name for m in re.findall(r"!\[[^\]]*\]\(([^)]+\.png)\)", path.read_text())}
    known = set(docs_figures.FIGURES) | set(docs_figures.MEASURED)
    assert shown and shown <= known, f"pictures without a command in bench/docs_figures.py: {shown - known}"
    for name, (page, cmd) in docs_figures.MEASURED.items():
        assert cmd in " ".join((ROOT / page).read_text().split()), f"{page} does not print the command of {name}: {cmd}"
    text = " ".join((ROOT / "docs" / "pictures.md").read_text().split())
    for name, cmd in docs_figures.FIGURES.items():
        assert f"`{cmd}`" in text, f"docs/pictures.md does not print the command of {name}: {cmd}"
    for cmd in docs_figures.DATA:
        assert cmd.removesuffix(" --quiet") in text, f"docs/pictures.md does not print the data's command: {cmd}"


# ---------------------------------------------------------------------------
# rules the pages keep

USER_PAGES = [p for p in DOCS if NOTES not in p.parents]
SCRATCH = re.compile(r"(?<![\w.])/tmp/")
ISSUE = re.compile(r"(?<![\w&/#-])#\d+\b|\b(?:issue|pull request|PR)s? #?\d+\b", re.I)
COMMIT = re.compile(r"\b(?=[0-9a-f]*\d)(?=[0-9a-f]*[a-f])[0-9a-f]{7,40}\b")


def _lines(path: Path):
    """(line number, text) of a page, the contents of its code blocks included."""
    return enumerate(path.read_text(encoding="utf-8").splitlines(), 1)


def test_no_scratch_paths_on_any_page():
    """No page names a scratch folder (/tmp/...): the notes keep what a run showed, not
    where it ran."""
    bad = [f"{_doc_id(p)}:{i}: {line.strip()[:100]}" for p in DOCS for i, line in _lines(p) if SCRATCH.search(line)]
    assert not bad, "scratch paths on the pages:\n" + "\n".join(bad)


def test_no_issue_or_commit_numbers_on_user_pages():
    """README.md and the guide say what the code does now; issue numbers, pull requests
    and commit ids belong to the design notes (docs/notes/) and the history."""
    bad = []
    for p in USER_PAGES:
        for i, line in _lines(p):
            for rx in (ISSUE, COMMIT):
                if m := rx.search(line):
                    bad.append(f"{_doc_id(p)}:{i}: {m.group(0)!r} in {line.strip()[:100]}")
    assert not bad, "issue or commit numbers on user pages:\n" + "\n".join(bad)


def test_the_rules_catch_what_they_are_for():
    assert SCRATCH.search("see /tmp/r30/out") and not SCRATCH.search("a/tmp/b")
    assert ISSUE.search("as issue 12 asks") and ISSUE.search("fixed in #12") and ISSUE.search("PR 7")
    assert not ISSUE.search("[`e2t synth`](#e2t-synth)") and not ISSUE.search("&#39;") and not ISSUE.search("C#1")
    assert COMMIT.search("the loop of commit 604009d") and COMMIT.search("at 6052526a")
    assert not COMMIT.search("1342f-cv-emg-pose-train@2") and not COMMIT.search("1677196800") and not COMMIT.search("deadbeef-free")


_LINK = re.compile(r"(?<!!)\[(?:[^\]\[]|\[[^\]]*\])*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)|!\[[^\]]*\]\(([^)\s]+)\)")


def _slug(heading: str) -> str:
    """The anchor Python-Markdown's toc (mkdocs) gives a heading."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # links: their text
    text = re.sub(r"[`*_]", "", text)
    text = re.sub(r"[^\w\s-]", "", text).strip().lower()
    return re.sub(r"[-\s]+", "-", text)


@functools.cache
def _anchors(path: Path) -> frozenset:
    text = path.read_text(encoding="utf-8")
    text = re.sub(r"^(`{3,}).*?^\1\s*$", "", text, flags=re.M | re.S)  # headings only outside code blocks
    return frozenset(_slug(m.group(1)) for m in re.finditer(r"^#{1,6}\s+(.*?)\s*#*\s*$", text, re.M))


def _links(path: Path):
    text = path.read_text(encoding="utf-8")
    text = re.sub(r"^(`{3,}).*?^\1\s*$", "", text, flags=re.M | re.S)  # not in code blocks
    text = re.sub(r"`[^`\n]*`", "", text)  # nor in code spans
    for m in _LINK.finditer(text):
        yield m.group(1) or m.group(2)


def test_relative_links_resolve():
    """Every relative link of README.md and docs/ names a file that exists, and every
    #anchor into a Markdown page one of its headings (mkdocs checks the site's again)."""
    bad = []
    for p in DOCS:
        for target in _links(p):
            if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:
                continue
            file, _, anchor = target.partition("#")
            dest = (p.parent / file).resolve() if file else p
            if not dest.exists():
                bad.append(f"{_doc_id(p)}: {target}: no such file")
            elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
                bad.append(f"{_doc_id(p)}: {target}: no heading #{anchor} in {dest.relative_to(ROOT)}")
    assert not bad, "broken links:\n" + "\n".join(bad)


API = (
    "e2t", "e2t.source", "e2t.tendon", "e2t.tendon.simulate", "e2t.hand", "e2t.store", "e2t.store.remote",
    "e2t.convert", "e2t.loader", "e2t.learn.tasks", "e2t.learn.fit", "e2t.learn.evaluate", "e2t.learn.checkpoint",
    "e2t.learn.sim_eval", "e2t.learn.cldm_stages", "e2t.learn.benchmark", "e2t.models", "e2t.stream",
    "e2t.stream.lsl", "e2t.stream.export",
)  # fmt: skip
"""The modules the API reference (docs/reference/) shows."""


def test_the_api_reference_shows_every_public_module():
    """Each module of API has its `::: module` block on a reference page, and no block
    names another module."""
    shown = set()
    for p in sorted((ROOT / "docs" / "reference").glob("*.md")):
        shown |= set(re.findall(r"^:::\s+(\S+)", p.read_text(encoding="utf-8"), re.M))
    assert shown == set(API), f"reference pages show {sorted(shown - set(API))} beyond API, lack {sorted(set(API) - shown)}"


def _public(mod) -> list[str]:
    if hasattr(mod, "__all__"):
        return list(mod.__all__)
    return [n for n, o in vars(mod).items() if not n.startswith("_") and getattr(o, "__module__", None) == mod.__name__]


@pytest.mark.parametrize("name", API)
def test_every_public_name_has_a_docstring(name):
    """Every module of the API reference, every public function and class it exports
    (`__all__`, or what it defines), and every public method and property of those
    classes has a docstring of its own."""
    import importlib
    import inspect

    try:
        mod = importlib.import_module(name)
    except ImportError as e:  # the models or stream extra
        pytest.skip(f"{name} needs {e.name} (an extra that is not installed)")
    missing = [] if (mod.__doc__ or "").strip() else [f"{name} (the module)"]
    for n in _public(mod):
        try:
            o = getattr(mod, n)  # a lazy package (e2t.stream) imports the extra here
        except ImportError as e:
            pytest.skip(f"{name}.{n} needs {e.name} (an extra that is not installed)")
        if not (inspect.isclass(o) or inspect.isroutine(o) or inspect.ismodule(o)):
            continue  # data: its docstring is the source's string after it, which the reference shows when there is one
        own = vars(o).get("__doc__") if inspect.isclass(o) else o.__doc__
        if not (own or "").strip():
            missing.append(f"{name}.{n}")
        if inspect.isclass(o) and o.__module__.startswith("e2t"):
            for k, v in vars(o).items():
                f = v.fget if isinstance(v, property) else getattr(v, "__func__", v)
                if not k.startswith("_") and (inspect.isroutine(f) or isinstance(v, property)) and not (f.__doc__ or "").strip():
                    missing.append(f"{name}.{n}.{k}")
    assert not missing, "public names without a docstring:\n" + "\n".join(missing)
