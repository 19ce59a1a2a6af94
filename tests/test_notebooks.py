"""Every notebook in notebooks/: stored without outputs, and runs top to bottom on a tiny run.

Notebooks read QUADSTEP_RUN_DIR (the session's tiny training run) and, where they train,
QUADSTEP_NOTEBOOK_TINY=1 (a run of seconds, with the tiny run's shapes and seed, so the
compilation cache serves the kernel too).  Each runs in a fresh kernel in its own directory.
"""

from pathlib import Path

import nbformat
import pytest

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))


def test_the_notebooks_are_there():
    names = {p.name for p in NOTEBOOKS}
    assert {"00_quickstart.ipynb", "01_paper_reproduction.ipynb", "02_analysis.ipynb"} <= names


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_stored_without_outputs(path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    for i, cell in enumerate(nb.cells):
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, (
                f"{path.name} cell {i} holds outputs; clear them before committing "
                "(jupyter nbconvert --clear-output --inplace)"
            )


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_runs_on_a_tiny_run(path, tiny_run, cache_dir, tmp_path, monkeypatch):
    from nbclient import NotebookClient

    monkeypatch.setenv("QUADSTEP_RUN_DIR", str(tiny_run[0]))
    monkeypatch.setenv("QUADSTEP_NOTEBOOK_TINY", "1")
    monkeypatch.setenv("QUADSTEP_CACHE_DIR", cache_dir)
    monkeypatch.delenv("XLA_FLAGS", raising=False)  # as a user's kernel: the notebook sets devices
    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    )
    client.execute()
    errors = [
        o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.output_type == "error"
    ]
    assert not errors, errors
    # the videos are in the outputs: a notebook that shows nothing has not shown the gait
    html = "".join(
        o.get("data", {}).get("text/html", "")
        for c in nb.cells
        if c.cell_type == "code"
        for o in c.get("outputs", [])
    )
    if "Video(" in "".join(c.source for c in nb.cells if c.cell_type == "code"):
        assert "<video" in html and "base64" in html


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebooks_use_only_the_public_api(path):
    """``import quadstep as qs`` and its public names; no module of the package's insides."""
    import re

    import quadstep as qs

    nb = nbformat.read(path, as_version=4)
    code = "\n".join(c.source for c in nb.cells if c.cell_type == "code")
    imports = re.findall(r"^\s*(?:from\s+(quadstep\S*)\s+import|import\s+(quadstep\S*))", code, re.M)
    assert imports and all(m in ("", "quadstep") for pair in imports for m in pair), imports
    used = set(re.findall(r"\bqs\.(\w+)", code))
    assert used <= set(qs.__all__), used - set(qs.__all__)
