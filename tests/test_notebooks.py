"""Every notebook runs top to bottom (toy sizes, seeded) and uses only public names."""

import pathlib
import re

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = sorted((pathlib.Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_runs(path, tmp_path):
    nb = nbformat.read(path, as_version=4)
    for cell in nb.cells:  # committed notebooks have their outputs stripped
        assert cell.get("outputs", []) == [] and cell.get("execution_count") is None
    NotebookClient(nb, timeout=200, kernel_name="python3",
                   resources={"metadata": {"path": str(tmp_path)}}).execute()
    errors = [o for c in nb.cells for o in c.get("outputs", []) if o.get("output_type") == "error"]
    assert not errors


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_markdown_renders(path):
    """Markdown cells are prose and headings, not shell escapes; the notebook opens with a title."""
    nb = nbformat.read(path, as_version=4)
    markdown = [cell.source for cell in nb.cells if cell.cell_type == "markdown"]
    assert markdown and markdown[0].startswith("# "), path.name
    for text in markdown:
        assert text.strip() and not text.lstrip().startswith("!"), (path.name, text[:60])


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_uses_public_names_only(path):
    """Code cells never reach into ``tpsn_jax._src`` (generators come from ``tpsn_jax.datasets``)."""
    nb = nbformat.read(path, as_version=4)
    code = "\n".join(cell.source for cell in nb.cells if cell.cell_type == "code")
    private = [line.strip() for line in code.splitlines() if re.search(r"\b_src\b", line)]
    assert not private, (path.name, private)
