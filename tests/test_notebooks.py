"""The notebooks run top to bottom in a fresh kernel (FRAPPE_NB_SMOKE=1) and print what they claim.

Each notebook runs in its own kernel with the working directory in a temporary folder; a failing
cell fails the test with its traceback. The checks read the cells' printed text and count the
figures, so a notebook that silently stops drawing or computing fails too.
"""

import pathlib
import re

import nbformat
import pytest
from conftest import QUICKSTART_GROUP
from nbclient import NotebookClient

NOTEBOOKS = pathlib.Path(__file__).resolve().parents[1] / "notebooks"
CELL_TIMEOUT = 600  # s; a generous bound per cell, the smoke runs take well under a minute


def _float(pattern, text):
  m = re.search(pattern, text)
  assert m, f"no match for {pattern!r} in the notebook's output:\n{text[-3000:]}"
  return [float(g) for g in m.groups()]


def check_01(text, images):
  (diff,) = _float(r"joints_only vs forward: max difference ([\d.]+) mm", text)
  assert diff < 0.01
  assert "gradient at the zero pose is finite: True" in text
  before, after = _float(r"wrist to target: ([\d.]+) cm -> ([\d.]+) cm", text)
  assert before > 30 and after < 0.2 * before
  statures = [float(s) for s in re.findall(r"stature ([\d.]+) m", text)]
  assert len(statures) == 3 and statures[0] < statures[1] < statures[2]
  assert abs(statures[1] - 1.70) < 0.03
  assert "skipped" in text or "licensed SMPL model" in text
  assert images >= 2


def check_02(text, images):
  weight, mean_load = _float(r"body weight (\d+) N; mat load: mean (\d+) N", text)
  assert 0.8 < mean_load / weight < 1.2  # walking: the mean ground reaction is the weight
  (agree,) = _float(r"recomputed labels agree on ([\d.]+)% of entries", text)
  assert agree == 100.0
  assert images >= 4


def check_03(text, images):
  assert re.search(r"FRAPPE beats pressure-only: (True|False)", text)
  assert "SYNTHETIC" in text
  (sequences,) = _float(r"(\d+) validation sequences predicted", text)
  assert sequences >= 1 and "drawn: S06/" in text
  assert images >= 5  # training curves per run; skeleton, root height, trajectory


def check_04(text, images):
  mpjpe, gmpjpe, gtraj = _float(r"shift: MPJPE ([\d.]+)  GMPJPE ([\d.]+)  GTraj ([\d.]+) mm", text)
  assert mpjpe < 1e-3 and abs(gmpjpe - 50.0) < 1e-3 and abs(gtraj - 50.0) < 1e-3
  (pa,) = _float(r"rotation \+ scale: PA-MPJPE ([\d.]+)", text)
  assert pa < 0.01
  noise, expected = _float(r"noise: GMPJPE ([\d.]+) mm \(expected ([\d.]+)\)", text)
  assert abs(noise - expected) < 0.5
  assert "vmap == leading dims: True" in text and "padded entries: 0.0" in text
  (gtraj,) = _float(r"GTraj = ([\d.]+) mm", text)
  assert abs(gtraj - 30.0) < 0.01
  assert "SYNTHETIC" in text and "| noisy copy (SYNTHETIC) |" in text


CHECKS = {
  "01_body_model": check_01,
  "02_pressure_and_contacts": check_02,
  "03_train_and_evaluate": check_03,
  "04_metrics": check_04,
}


def test_every_notebook_is_tested():
  assert sorted(p.stem for p in NOTEBOOKS.glob("*.ipynb")) == sorted(CHECKS)


def test_notebooks_are_saved_without_outputs():
  for path in sorted(NOTEBOOKS.glob("*.ipynb")):
    nb = nbformat.read(path, as_version=4)
    for cell in nb.cells:
      if cell.cell_type == "code":
        assert not cell.outputs and cell.execution_count is None, f"{path.name} has outputs"
    first = next(c for c in nb.cells if c.cell_type == "code").source
    # The speed settings (and the jaxlib workaround) must precede any JAX import.
    assert first.index("_env.apply_speed_settings()") < first.find("import jax") or (
      "import jax" not in first
    )
    assert 'SMOKE = os.environ.get("FRAPPE_NB_SMOKE") == "1"' in first


# Notebook 03 reads the smoke quickstart test_cli's quickstart test checks (it runs once, on the
# worker of their group) rather than training it again.
@pytest.mark.parametrize(
  "name",
  [
    pytest.param(n, marks=pytest.mark.xdist_group(QUICKSTART_GROUP)) if n.startswith("03") else n
    for n in sorted(CHECKS)
  ],
)
def test_notebook_runs(name, tmp_path, monkeypatch, request):
  monkeypatch.setenv("FRAPPE_NB_SMOKE", "1")
  monkeypatch.setenv("MPLBACKEND", "Agg")
  if name.startswith("03"):
    workdir, proc = request.getfixturevalue("smoke_quickstart")
    assert proc.returncode == 0, proc.stderr
    monkeypatch.setenv("FRAPPE_NB_QUICKSTART", str(workdir))
  nb = nbformat.read(NOTEBOOKS / f"{name}.ipynb", as_version=4)
  client = NotebookClient(
    nb, timeout=CELL_TIMEOUT, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
  )
  client.execute()
  text, images = [], 0
  for cell in nb.cells:
    for out in cell.get("outputs", []):
      if out.output_type == "stream":
        text.append(out.text)
      elif out.output_type in ("execute_result", "display_data"):
        images += "image/png" in out.data
        text.append(out.data.get("text/markdown", "") + out.data.get("text/plain", ""))
  CHECKS[name]("".join(text), images)
