"""``frappe_jax._files``: atomic writes and the check that keeps them inside their output folder
(issue 28)."""

import os

import pytest

from frappe_jax import _files


@pytest.fixture
def folders(tmp_path):
  """``(out, elsewhere)``: an output folder and, beside it, a folder holding a file of the user's
  that no write under ``out`` may touch."""
  out, elsewhere = tmp_path / "out", tmp_path / "elsewhere"
  out.mkdir()
  (elsewhere / "walk").mkdir(parents=True)
  (elsewhere / "walk" / "pred_smpl.npz").write_bytes(b"the user's")
  return out, elsewhere


def test_a_link_under_the_folder_leading_out_is_refused_and_nothing_written(folders):
  out, elsewhere = folders
  (out / "S01").symlink_to(elsewhere)
  before = sorted(p.name for p in elsewhere.rglob("*"))
  target = out / "S01" / "walk" / "pred_smpl.npz"
  with pytest.raises(_files.OutsideFolderError) as e:
    _files.atomic_write_bytes(target, b"new", inside=out)
  assert isinstance(e.value, ValueError)  # the CLI prints it as one line
  message = str(e.value)
  assert str(target) in message and str(out / "S01") in message and str(out) in message
  assert "leads out of the output folder" in message
  assert (elsewhere / "walk" / "pred_smpl.npz").read_bytes() == b"the user's"
  assert sorted(p.name for p in elsewhere.rglob("*")) == before  # no temporary either
  with pytest.raises(_files.OutsideFolderError):  # the folder helper too: nothing created
    _files.makedirs(out / "S01" / "new", inside=out)
  assert not (elsewhere / "new").exists()
  # Without ``inside`` nothing is checked: writers that are not under an output folder.
  _files.atomic_write_bytes(out / "S01" / "free.txt", b"x")
  assert (elsewhere / "free.txt").read_bytes() == b"x"


def test_a_deeper_link_and_a_final_name_leading_out_are_refused(folders):
  out, elsewhere = folders
  (out / "S01" / "synth").mkdir(parents=True)
  (out / "S01" / "synth" / "walk").symlink_to(elsewhere / "walk")
  with pytest.raises(_files.OutsideFolderError, match="walk is a symlink"):
    _files.atomic_write_bytes(out / "S01" / "synth" / "walk" / "pred_smpl.npz", b"n", inside=out)
  (out / "predict.json").symlink_to(elsewhere / "walk" / "pred_smpl.npz")
  with pytest.raises(_files.OutsideFolderError, match="predict.json is a symlink"):
    _files.atomic_write_bytes(out / "predict.json", b"n", inside=out)
  dangling = out / "index.json"
  dangling.symlink_to(elsewhere / "missing.json")  # leads out even though nothing is there yet
  with pytest.raises(_files.OutsideFolderError):
    _files.atomic_write_bytes(dangling, b"n", inside=out)
  assert not (elsewhere / "missing.json").exists()
  assert (elsewhere / "walk" / "pred_smpl.npz").read_bytes() == b"the user's"


def test_paths_not_under_the_folder_are_refused(folders):
  out, _ = folders
  for path in (out / ".." / "x.npz", out.parent / "x.npz", out):
    with pytest.raises(_files.OutsideFolderError, match="not inside the output folder"):
      _files.check_inside(path, out)
  assert not (out.parent / "x.npz").exists()


def test_links_staying_inside_and_a_linked_folder_itself_are_fine(folders, tmp_path):
  out, elsewhere = folders
  (out / "store" / "walk").mkdir(parents=True)
  (out / "S01").symlink_to(out / "store")  # absolute, stays inside
  (out / "S02").symlink_to("store")  # relative, stays inside
  _files.atomic_write_bytes(out / "S01" / "walk" / "a.npz", b"a", inside=out)
  _files.atomic_write_bytes(out / "S02" / "walk" / "b.npz", b"b", inside=out)
  _files.makedirs(out / "S01" / "jump", inside=out)
  assert sorted(p.name for p in (out / "store").rglob("*")) == ["a.npz", "b.npz", "jump", "walk"]
  # The output folder the user names may itself be a link (their choice); only what lies under
  # it is checked, against where it really is.
  alias = tmp_path / "alias"
  alias.symlink_to(out)
  _files.atomic_write_bytes(alias / "S01" / "walk" / "c.npz", b"c", inside=alias)
  assert (out / "store" / "walk" / "c.npz").read_bytes() == b"c"
  with pytest.raises(_files.OutsideFolderError):
    (out / "S03").symlink_to(elsewhere)
    _files.atomic_write_bytes(alias / "S03" / "x.npz", b"x", inside=alias)
  # A relative folder and path (resolved against the working directory) are the same check.
  cwd = os.getcwd()
  os.chdir(tmp_path)
  try:
    _files.atomic_write_bytes("out/S02/walk/d.npz", b"d", inside="out")
    with pytest.raises(_files.OutsideFolderError):
      _files.atomic_write_bytes("out/S03/d.npz", b"d", inside="out")
  finally:
    os.chdir(cwd)
  assert (out / "store" / "walk" / "d.npz").read_bytes() == b"d"


def test_a_link_planted_while_the_file_is_written_is_refused_before_the_rename(folders):
  out, elsewhere = folders
  (out / "S01").mkdir()

  def write(f):
    f.write(b"new")
    os.rename(out / "S01", out / "moved")  # the folder swapped for a link mid-write
    (out / "S01").symlink_to(elsewhere / "walk")

  with pytest.raises(_files.OutsideFolderError):
    _files.atomic_write(out / "S01" / "pred_smpl.npz", write, inside=out)
  assert (elsewhere / "walk" / "pred_smpl.npz").read_bytes() == b"the user's"
  assert os.listdir(elsewhere / "walk") == ["pred_smpl.npz"]


def test_atomic_write_replaces_whole_and_leaves_no_temporary(tmp_path):
  target = tmp_path / "a" / "b.bin"
  _files.atomic_write_bytes(target, b"one", inside=tmp_path)
  _files.atomic_write_bytes(target, b"two", inside=tmp_path)

  def fail(f):
    f.write(b"half")
    raise OSError("disk full")

  with pytest.raises(OSError, match="disk full"):
    _files.atomic_write(target, fail, inside=tmp_path)
  assert target.read_bytes() == b"two" and os.listdir(target.parent) == ["b.bin"]


def test_a_dotdot_after_a_link_is_judged_where_the_system_takes_it(folders):
  # ``out/S01/../x`` reads as ``out/x``, but the system applies ``..`` to where S01 leads.
  out, elsewhere = folders
  (out / "S01").symlink_to(elsewhere / "walk")
  target = os.path.join(out, "S01", "..", "pred_smpl.npz")
  with pytest.raises(_files.OutsideFolderError, match="outside the output folder") as e:
    _files.atomic_write_bytes(target, b"new", inside=out)
  assert target in str(e.value) and str(elsewhere / "pred_smpl.npz") in str(e.value)
  assert not (elsewhere / "pred_smpl.npz").exists() and not (out / "pred_smpl.npz").exists()
  (out / "real").mkdir()  # through a real folder ``..`` stays where it reads
  _files.atomic_write_bytes(os.path.join(out, "real", "..", "ok.bin"), b"ok", inside=out)
  assert (out / "ok.bin").read_bytes() == b"ok"


def test_the_lock_file_of_a_directory_is_no_link_leading_out(folders):
  # Taking the lock truncates and writes the file: a planted link would wipe the user's file.
  out, elsewhere = folders
  user = elsewhere / "walk" / "pred_smpl.npz"
  (out / ".lock").symlink_to(user)
  with pytest.raises(_files.OutsideFolderError, match=r"\.lock is a symlink"):
    with _files.exclusive(out):
      pass
  assert user.read_bytes() == b"the user's"
  (out / ".lock").unlink()
  with _files.exclusive(out):
    assert (out / ".lock").read_text().strip() == str(os.getpid())
