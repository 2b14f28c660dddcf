"""Every file, module and section that the repository's text refers to is in the repository.

A user has the repository and nothing else, so code, docs, notebooks and README may only point
at what it holds. The scan covers every tracked text file (`git ls-files`: `.py`, `.md`,
`.ipynb`, `.toml`, `.txt`, `.cfg`, `.yml`, `.yaml`; in a notebook, the source of its cells)
except this one, which has to spell out the patterns; what they refer to may be tracked or a
new file git would pick up (untracked and not ignored). It flags:

1. *Repository paths that do not exist.* A token that starts with a directory git tracks at the
   top level (`docs/`, `jaxsbw/`, `tests/`, `experiments/`, `notebooks/`, ...), and is not the
   tail of a longer path, must name a tracked file or directory. Backticks make no difference.
   A pytest node id (`tests/test_x.py::test_y`) or a `:line` suffix is cut off first; a glob
   (`docs/*.md`) must match a tracked file; a template (`docs/{name}.png`, `docs/<name>.md`) is
   skipped. Output paths outside the tracked directories (`results/report.md`, `DIR/report.md`,
   `--out out/`) are what a command writes and are not checked: a generator that writes into a
   tracked directory commits its output there.
2. *Relative Markdown links and images* (`[text](target)`, `![alt](target)`) in `.md` files and
   notebook Markdown cells must resolve, from the file's own directory, to a tracked file; a
   `#section` on a Markdown target must be one of that page's headings (GitHub's anchors:
   lower case, punctuation dropped, spaces as hyphens). `http(s)://`, `mailto:` and in-page
   `#...` links are not checked.
3. *Private module paths that do not exist*: `jaxsbw._name` must be a module or package of
   `jaxsbw/` (public `jaxsbw.name` attributes are the API tests' business).
4. *Notes that only the developers have*: the restored-model notes' file name in capitals (the
   project's page is the lower-case `docs/model.md`), the developers' `shared` folder, and
   references to the project's tracker (the word followed by a number, with or without `#`).
   A journal's volume-and-number is a citation, and an upstream project's tracker (jax's, say,
   or a URL to it) is public: both are allowed. The cases below spell the flagged words from
   parts, so that this file cites nothing itself.
"""

import fnmatch
import json
import posixpath
import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# The flagged words, from parts (see the module docstring).
NOTES = "MODEL" + ".md"
SHARED = ".." + "/shared"
ISSUE = "iss" + "ue"
THIS = Path(__file__).resolve().relative_to(ROOT).as_posix()
TEXT_SUFFIXES = (".py", ".md", ".ipynb", ".toml", ".txt", ".cfg", ".yml", ".yaml")

_DEVELOPER_NOTES = re.compile(
    r"MODEL\.md"  # the restored-model notes (case-sensitive: docs/model.md is the project's page)
    r"|(?<![\w-])(?:\.\./)+shared\b|/work/shared\b|\bshared/(?:paper|PERF-NOTES|STYLE|repro|hooks)\b"
)
_TRACKER = re.compile(r"\bissues?\s*(?:no\.?\s*)?#?\d+", re.IGNORECASE)
_JOURNAL_ISSUE = re.compile(r"volume\s+\d+,?\s*$", re.IGNORECASE)
# An upstream project's tracker is public: jax's is a reference a user can follow.
_UPSTREAM_ISSUE = re.compile(
    r"\b(?:jax|jaxlib|xla|diffrax|equinox|optimistix|optax|lineax|numpy|scipy|matplotlib|pytest)\s+$",
    re.IGNORECASE,
)
_MD_LINK = re.compile(r"!?\[[^\]\n]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_PRIVATE_MODULE = re.compile(r"(?<![\w.])jaxsbw\.(_\w+)")
_TRAILING = ".,:;!?)]}'\"`*"


def tracked_files(*options: str) -> list[str]:
    """`git ls-files` (with `options`), as paths relative to the repository root."""
    try:
        listing = subprocess.run(
            ["git", "ls-files", "-z", *options], cwd=ROOT, capture_output=True, text=True, check=True, timeout=60
        ).stdout
    except (OSError, subprocess.SubprocessError):
        pytest.skip("not a git work tree: the tracked files are unknown")
    return [f for f in listing.split("\0") if f]


def _directories(files) -> set[str]:
    dirs = set()
    for f in files:
        parts = f.split("/")[:-1]
        dirs.update("/".join(parts[: i + 1]) for i in range(len(parts)))
    return dirs


def _path_pattern(top_dirs) -> re.Pattern:
    names = "|".join(re.escape(d) for d in sorted(top_dirs, key=len, reverse=True))
    # Not the tail of a longer path or a name (`results/docs/x`, `my_tests/`): no word
    # character, slash, dot or hyphen just before. A leading `./` is allowed.
    return re.compile(rf"(?<![\w/.\-])(?:\./)?(?:{names})/[\w./*\-]*")


def headings(markdown: str) -> set[str]:
    """GitHub's anchors for the headings of a Markdown page."""
    anchors = set()
    in_code = False
    for line in markdown.splitlines():
        if line.startswith("```"):
            in_code = not in_code
        match = None if in_code else re.match(r"#{1,6}\s+(.*?)\s*#*\s*$", line)
        if match:
            title = re.sub(r"[`*_]", "", match.group(1)).lower()
            anchors.add(re.sub(r"[^\w\- ]", "", title).replace(" ", "-"))
    return anchors


def _segments(path: str, text: str):
    """`(where, text, is_markdown)` pieces of one file: a notebook by cell, anything else whole."""
    if path.endswith(".ipynb"):
        for i, cell in enumerate(json.loads(text)["cells"]):
            source = "".join(cell.get("source", []))
            yield f"{path} cell {i}", source, cell.get("cell_type") == "markdown"
    else:
        yield path, text, path.endswith(".md")


def dangling_references(path: str, text: str, files, read=None) -> list[str]:
    """Every reference in `text` (the content of the tracked file `path`) to something that is
    not in the repository whose tracked files are `files`; `read(path)` gives a tracked file's
    text, for checking `#section` anchors. One line per finding, `where: what`."""
    files = set(files)
    dirs = _directories(files)
    top_dirs = {d for d in dirs if "/" not in d}
    path_pattern = _path_pattern(top_dirs)
    found = []
    for where, segment, is_markdown in _segments(path, text):

        def report(offset, what):
            line = segment.count("\n", 0, offset) + 1
            found.append(f"{where}:{line}: {what}")

        for m in _DEVELOPER_NOTES.finditer(segment):
            report(m.start(), f"refers to developer notes a user does not have: {m.group(0)!r}")
        for m in _TRACKER.finditer(segment):
            before = segment[max(0, m.start() - 20) : m.start()]
            if not (_JOURNAL_ISSUE.search(before) or _UPSTREAM_ISSUE.search(before)):
                report(m.start(), f"refers to an issue tracker a user does not have: {m.group(0)!r}")
        for m in path_pattern.finditer(segment):
            if segment[m.end() : m.end() + 1] in ("{", "<", "$"):
                continue  # a template: the rest of the name is filled in
            ref = m.group(0).split("::")[0].rstrip(_TRAILING)
            ref = ref[2:] if ref.startswith("./") else ref
            ref = re.sub(r":\d+$", "", ref).rstrip("/")
            if "*" in ref:
                exists = any(fnmatch.fnmatch(f, ref) for f in files)
            else:
                exists = ref in files or ref in dirs
            if not exists:
                report(m.start(), f"no such file or directory in the repository: {ref!r}")
        for m in _PRIVATE_MODULE.finditer(segment):
            module = m.group(1)
            if f"jaxsbw/{module}.py" not in files and f"jaxsbw/{module}" not in dirs:
                report(m.start(), f"no such module: 'jaxsbw.{module}'")
        if is_markdown:
            for m in _MD_LINK.finditer(segment):
                target = m.group(1)
                if "://" in target or target.startswith(("#", "mailto:")):
                    continue
                file_part, _, anchor = target.partition("#")
                resolved = posixpath.normpath(posixpath.join(posixpath.dirname(path), file_part))
                if resolved not in files and resolved not in dirs:
                    report(m.start(), f"link to a file not in the repository: {target!r}")
                elif anchor and resolved.endswith(".md") and read is not None:
                    if anchor not in headings(read(resolved)):
                        report(m.start(), f"link to a section {resolved} does not have: {target!r}")
    return found


def _scanned(files) -> list[str]:
    return [f for f in files if f.endswith(TEXT_SUFFIXES) and f != THIS and (ROOT / f).is_file()]


def test_the_repository_refers_only_to_what_it_holds():
    files = tracked_files()
    # A new file that git would pick up (untracked, not ignored) counts as present, so that
    # work in progress can refer to it; a fresh clone without it still fails here.
    present = files + tracked_files("--others", "--exclude-standard")
    texts = {}

    def read(path):
        if path not in texts:
            texts[path] = (ROOT / path).read_text(encoding="utf-8")
        return texts[path]

    found = [line for f in _scanned(files) for line in dangling_references(f, read(f), present, read)]
    assert not found, "references to what the repository does not hold:\n" + "\n".join(found)


# --- The rules themselves, on text with known answers ------------------------------------------

FILES = ["README.md", "docs/model.md", "docs/engine.md", "docs/fig.png", "jaxsbw/_engine.py",
         "jaxsbw/_model/loop.py", "tests/test_loop.py", "notebooks/01_tour.ipynb"]
PAGES = {"docs/model.md": "# The model\n\n## 7. The sampled-data controller\n\n```\n# not a heading\n```\n"}


def _flags(text, path="docs/engine.md"):
    return dangling_references(path, text, FILES, PAGES.__getitem__)


@pytest.mark.parametrize(
    "text",
    [
        "See `docs/model.md` and docs/engine.md.",
        "The engine (`jaxsbw/_engine.py`, jaxsbw/_model/, `tests/test_loop.py::test_x`).",
        "As in docs/model.md: the loop; also notebooks/01_tour.ipynb:3.",
        "Figures: `docs/*.png`; templates `docs/{name}.md` and docs/<page>.md.",
        "It writes `results/report.md`, `DIR/report.md` and out/docs/x.md.",
        "[the model](model.md), [loop](model.md#7-the-sampled-data-controller), ![fig](fig.png)",
        "[home](../README.md), [web](https://example.org/x.md), [here](#the-engine)",
        "`jaxsbw._engine`, `jaxsbw._model.loop`, jaxsbw.simulate",
        f"Engineering Journal, Volume 20, {ISSUE.title()} 5 (2016).",
        f"slow on scalar carries (jax {ISSUE} 40150; https://github.com/jax-ml/jax/{ISSUE}s/40150)",
        f"This is an {ISSUE} for later; the t{ISSUE} 3 is not one.",
    ],
)
def test_legitimate_references_pass(text):
    assert _flags(text) == []


@pytest.mark.parametrize(
    "text, what",
    [
        (f"See {NOTES} section 6.", "developer notes"),
        (f"Facts in {SHARED}/paper.", "developer notes"),
        ("as in sha" + "red/PERF-NOTES.md", "developer notes"),
        (f"friction-aware tires ({ISSUE} 7)", "issue tracker"),
        (f"{ISSUE.title()} 3's figures", "issue tracker"),
        (f"see {ISSUE}s #12", "issue tracker"),
        ("the code is `jaxsbw/_params.py`", "no such file"),
        ("the controller (jaxsbw/_controller.py).", "no such file"),
        ("Run tests/test_nothing.py::test_x", "no such file"),
        ("all of `docs/*.csv`", "no such file"),
        ("the factors of `jaxsbw._presets`", "no such module"),
        ("[the choices](choices.md)", "link to a file"),
        ("![fig](docs/fig.png)", "link to a file"),  # relative to docs/, so docs/docs/fig.png
        ("[loop](model.md#the-loop)", "link to a section"),
        ("[code](model.md#not-a-heading)", "link to a section"),
    ],
)
def test_dangling_references_are_flagged(text, what):
    found = _flags(text)
    assert len(found) == 1 and what in found[0], found


def test_notebook_cells_are_scanned_and_located():
    notebook = json.dumps({"cells": [
        {"cell_type": "markdown", "source": ["# Tour\n", "[docs](../docs/model.md)\n"]},
        {"cell_type": "code", "source": ["# from docs/missing.md\n", f"x = 1  # {ISSUE} 4\n"]},
        {"cell_type": "markdown", "source": ["[gone](../docs/gone.md)"]},
    ]})
    found = dangling_references("notebooks/01_tour.ipynb", notebook, FILES, PAGES.__getitem__)
    assert sorted(f.split(": ")[0] for f in found) == [
        "notebooks/01_tour.ipynb cell 1:1", "notebooks/01_tour.ipynb cell 1:2", "notebooks/01_tour.ipynb cell 2:1"
    ], found
