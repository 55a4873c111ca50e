"""Every notebook under notebooks/ runs top to bottom on the tiny preset (nbclient), outputs stripped in the repo."""

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = sorted((Path(__file__).parents[1] / "notebooks").glob("*.ipynb"))


def test_the_four_notebooks_are_there():
    assert [p.stem for p in NOTEBOOKS] == ["01_data_explorer", "02_generation", "03_latent_pca", "04_planning"]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_is_stored_without_outputs(path):
    notebook = nbformat.read(path, as_version=4)
    for cell in notebook.cells:
        if cell.cell_type == "code":
            assert not cell.outputs and cell.execution_count is None, f"{path.name}: strip the outputs before committing"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_a_notebook_that_trains_a_planner_names_its_video_checkpoint(path):
    """A fit under another --trainer.default_root_dir than outputs/tiny would resolve
    ``video_checkpoint: auto`` there, find no stage-2 checkpoint and plan on an untrained Video DiT,
    whatever stage-2 checkpoint the notebook found and printed."""
    notebook = nbformat.read(path, as_version=4)
    for cell in notebook.cells:
        if cell.cell_type == "code" and '"fit"' in cell.source and "configs/stage3.yaml" in cell.source:
            assert "--model.init_args.video_checkpoint=" in cell.source, f"{path.name}: pass the stage-2 checkpoint it found"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs_top_to_bottom(path, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # outputs/ of the repository are not used: the notebooks start from nothing
    notebook = nbformat.read(path, as_version=4)
    # Run from a copy of the layout the notebook expects: a repository root with configs/ and notebooks/.
    root = tmp_path / "repo"
    (root / "notebooks").mkdir(parents=True)
    (root / "configs").symlink_to(path.parents[1] / "configs")
    client = NotebookClient(notebook, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(root / "notebooks")}})
    client.execute()  # raises CellExecutionError naming the cell when one fails
    images = sum("image/png" in output.get("data", {}) for cell in notebook.cells for output in cell.get("outputs", []))
    assert images >= 1, f"{path.name} drew nothing"
    nbformat.write(notebook, tmp_path / path.name)
