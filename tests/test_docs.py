"""The repository stands alone: the documents it refers to exist, and docs/model.md's parameter
table is the one the code has."""

import re
import subprocess
from pathlib import Path

from pamjax.params import parameter_markdown

ROOT = Path(__file__).resolve().parents[1]
SHARED = "/".join(["..", "shared"])  # built, so that this file does not match itself


def test_model_doc_lists_every_parameter_as_the_code_has_it():
    text = (ROOT / "docs" / "model.md").read_text(encoding="utf-8")
    assert parameter_markdown() in text, "regenerate §10 of docs/model.md with `pamjax params`"


def test_every_referenced_document_is_in_the_repository():
    tracked = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True).stdout.split()
    if not tracked:  # not a git checkout (an sdist): fall back to the files on disk
        tracked = [str(p.relative_to(ROOT)) for p in ROOT.rglob("*") if p.is_file()]
    names = {Path(t).name for t in tracked}
    missing = set()
    for rel in tracked:
        if not rel.endswith((".py", ".md", ".toml")):
            continue
        text = (ROOT / rel).read_text(encoding="utf-8", errors="replace")
        if SHARED in text:
            missing.add(f"{rel}: {SHARED}")
        # documents: capitalised names (README.md) and anything under docs/; not generated
        # outputs such as bench.md or report.md
        for doc in re.findall(r"\b(docs/[\w-]+\.md|[A-Z][\w-]*\.md)\b", text):
            if (doc.startswith("docs/") and doc not in tracked) or (not doc.startswith("docs/") and doc not in names):
                missing.add(f"{rel}: {doc}")
    assert not missing, sorted(missing)


def _python_blocks(path: Path) -> list[str]:
    return re.findall(r"```python\n(.*?)```", path.read_text(encoding="utf-8"), flags=re.S)


def test_the_readme_python_block_runs_on_its_own_as_written(tmp_path):
    """Copied into a fresh interpreter in an empty folder, the front page's code runs, and the
    batch line prints what its comment says."""
    import sys

    (block,) = _python_blocks(ROOT / "README.md")
    run = subprocess.run([sys.executable, "-c", block], cwd=tmp_path, capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stderr[-2000:]
    last = run.stdout.strip().splitlines()[-1]
    assert last == "0 (8, 400, 2)", run.stdout


def test_the_batched_rollout_block_of_the_commands_page_runs_as_written(tmp_path):
    """docs/commands.md's second block (the public batched rollout) in a fresh interpreter."""
    import sys

    block = _python_blocks(ROOT / "docs" / "commands.md")[1]
    run = subprocess.run([sys.executable, "-c", block], cwd=tmp_path, capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stderr[-2000:]
    assert run.stdout.strip().splitlines()[-1] == "(64,) True", run.stdout
