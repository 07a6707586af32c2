"""Body-model files: SMPL ``.pkl`` (chumpy inside, chumpy not needed), smplx-style and our ``.npz``.

Reading rules (docs/body.md#file-formats): a file is untrusted. A pickle goes through the
restricted unpickler of ``frappe_jax._pickle`` (which also bounds what it may allocate by the file's
size); an ``.npz`` is read member by member without pickle, each header checked against its
member's size before anything is allocated. Only the seven arrays smplx's SMPL consumes are
materialised (``v_template``, ``shapedirs``, ``posedirs``, ``J_regressor``, ``weights``,
``kintree_table``, ``f``); other keys (``J``, ``bs_style``, priors, strings stored as 0-d arrays)
are ignored: never read from an ``.npz``, never densified from a pickle. Our own ``.npz``
(``save_body_model``) stores the same seven keys plus the model's name, landmark and foot vertex
ids and a format version.
"""

import hashlib
import os

import numpy as np

from .. import _checks
from .._files import atomic_write
from .._pickle import BadFileError, NpzArchive, open_regular, plain_array, safe_load_pickle
from .model import BodyModel, make_body_model

FORMAT_VERSION = 1
_VERSION_KEY = "frappe_body_model_version"
_KEYS = ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "kintree_table", "f")
_OWN_KEYS = ("name", "landmark_ids", "foot_ids")
_ZIP_MAGICS = (b"PK\x03\x04", b"PK\x05\x06")  # a zip's first local header, or an empty zip


def _check_keys(source: str, keys) -> None:
  missing = [k for k in _KEYS if k not in keys]
  if len(missing) == len(_KEYS):
    found = ", ".join(sorted(map(str, keys))[:12]) or "none"
    raise ValueError(
      f"{source}: not an SMPL-layout body model: expected the keys {', '.join(_KEYS)}, "
      f"found {found}"
    )
  if missing:
    raise ValueError(
      f"{source}: missing key{'s' if len(missing) > 1 else ''} {', '.join(map(repr, missing))} "
      f"(an SMPL-layout body model has {', '.join(_KEYS)})"
    )


def _read_pickle(f, source: str) -> dict:
  try:
    obj = safe_load_pickle(f, source=source, encoding="latin1")
  except BadFileError:  # unsafe, oversized, or malformed inside: the message says so
    raise
  except ValueError as e:
    cause = e.__cause__ or e
    raise ValueError(
      f"{source}: not a body model file: expected an SMPL .pkl (a pickled dict) or an .npz "
      f"archive ({type(cause).__name__}: {cause})"
    ) from e
  if not isinstance(obj, dict):
    raise ValueError(
      f"{source}: expected a pickled dict of SMPL arrays ({', '.join(_KEYS)}), "
      f"got {type(obj).__name__}"
    )
  _check_keys(source, obj)
  return obj


def _read_npz(source: str) -> dict:
  with NpzArchive(source) as archive:
    _check_keys(source, archive.files)
    wanted = _KEYS + ((_VERSION_KEY,) + _OWN_KEYS if _VERSION_KEY in archive.files else ())
    return {key: archive[key] for key in wanted if key in archive.files}


def _array(source: str, key: str, value) -> np.ndarray:
  # Arrays, numbers and the chumpy and scipy.sparse stubs only (plain_array): np.asarray of a
  # pickle's nested lists would expand the references they share. A derived chumpy node has no
  # array, and a sparse matrix is densified within its file's budget.
  where = f"{source}: key {key!r}"
  try:
    return plain_array(value, where)
  except BadFileError as e:  # e.g. a sparse matrix too large to densify: keep its type
    raise type(e)(f"{where}: {str(e).removeprefix(f'{source}: ')}") from e
  except ValueError as e:
    if str(e).startswith(where):
      raise
    raise ValueError(f"{where} cannot be read as an array ({e})") from e
  except Exception as e:  # a malformed stub state fails in numpy with another type
    raise ValueError(f"{where} cannot be read as an array ({type(e).__name__}: {e})") from e


def _build(data: dict, source: str, num_betas: int | None) -> BodyModel:
  a = {key: _array(source, key, data[key]) for key in _KEYS}
  shapedirs = a["shapedirs"]
  if num_betas is not None and shapedirs.ndim == 3:  # other ranks: make_body_model reports them
    if shapedirs.shape[-1] < num_betas:
      raise ValueError(
        f"{source}: key 'shapedirs' holds {shapedirs.shape[-1]} shape directions, fewer than "
        f"num_betas={num_betas}"
      )
    shapedirs = shapedirs[:, :, :num_betas]
  kintree = a["kintree_table"]
  if not np.issubdtype(kintree.dtype, np.number):
    raise ValueError(f"{source}: key 'kintree_table' must be numeric, got dtype {kintree.dtype}")
  if kintree.ndim != 2 or kintree.shape[0] != 2:
    raise ValueError(
      f"{source}: key 'kintree_table' has shape {kintree.shape}, expected (2, 24) (row 0 = parents)"
    )
  own = {}
  if _VERSION_KEY in data:
    version = _array(source, _VERSION_KEY, data[_VERSION_KEY])
    if version.shape != () or not np.issubdtype(version.dtype, np.integer):
      raise ValueError(f"{source}: key {_VERSION_KEY!r} is not an integer")
    version = int(version)
    if not 1 <= version <= FORMAT_VERSION:
      raise ValueError(
        f"{source}: body-model format version {version}; this frappe_jax reads versions up to "
        f"{FORMAT_VERSION}"
      )
    own = {k: _array(source, k, data[k]) for k in _OWN_KEYS if k in data}
    if "name" in own and not (own["name"].shape == () and own["name"].dtype.kind == "U"):
      raise ValueError(f"{source}: key 'name' must be a string")
  return make_body_model(
    a["v_template"],
    shapedirs,
    a["posedirs"],
    a["J_regressor"],
    a["weights"],
    a["f"],
    parents=kintree[0],
    name=str(own["name"]) if "name" in own else os.path.basename(source),
    landmark_ids=own.get("landmark_ids"),
    foot_ids=own.get("foot_ids"),
    source=source,
  )


def load_body_model(path, num_betas: int | None = 10) -> BodyModel:
  """Load an SMPL-layout body model file.

  Accepts SMPL's ``.pkl`` as distributed (Python-2 pickles with chumpy objects and a
  ``scipy.sparse`` ``J_regressor``; neither chumpy nor scipy is imported), smplx-style ``.npz``
  archives and the ``.npz`` that ``save_body_model`` writes. The format is recognised from the
  content, not the file name.

  Args:
    path: the model file.
    num_betas: shape directions to keep (``shapedirs[:, :, :num_betas]``; SMPL v1.1.0 files hold
      300); None keeps all of them.

  Returns:
    The validated ``BodyModel`` (float32 arrays, int32 faces, root parent -1), named after the file
    (e.g. ``"SMPL_NEUTRAL.pkl"``) or, for our own ``.npz``, with the name it was saved with.

  Raises:
    UnsafePickleError: a pickle names code outside the restricted unpickler's allowlist.
    OversizeError: the file asks for more memory than its size accounts for (a pickle calling
      ``bytearray(10**9)``, a sparse matrix of a huge shape, a zip bomb).
    ValueError: naming the file (and the key) when it is not a regular file, not a body model, is
      truncated or
      corrupt, lacks a key, holds a non-numeric or wrongly shaped array, or has fewer than
      ``num_betas`` shape directions.
  """
  if num_betas is not None:
    _checks.integer(num_betas, "num_betas (or None)")
  source = os.fspath(path)
  with open_regular(source) as f:
    is_zip = f.read(4) in _ZIP_MAGICS
    if not is_zip:
      f.seek(0)
      data = _read_pickle(f, source)
  if is_zip:
    data = _read_npz(source)
  return _build(data, source, num_betas)


def save_body_model(model: BodyModel, path) -> None:
  """Write ``model`` to an ``.npz`` that ``load_body_model`` reads back exactly.

  The file is written atomically: to a temporary file in the same directory, flushed to disk,
  then renamed over ``path``, so a crash never leaves a half-written model behind.

  Args:
    model: the body model.
    path: the target file; it must end in ``.npz`` (which also keeps a licensed SMPL ``.pkl`` from
      being overwritten by mistake).

  Raises:
    TypeError: ``model`` is not a ``BodyModel``.
    ValueError: ``path`` does not end in ``.npz``.
  """
  if not isinstance(model, BodyModel):
    raise TypeError(f"model must be a BodyModel, got {type(model).__name__}")
  target = os.fspath(path)
  if not target.endswith(".npz"):
    raise ValueError(f"path must end in .npz, got {target!r}")
  parents = np.asarray(model.parents, dtype=np.int64)
  arrays = {
    _VERSION_KEY: np.asarray(FORMAT_VERSION, dtype=np.int64),
    "name": np.asarray(model.name),
    "v_template": np.asarray(model.v_template),
    "shapedirs": np.asarray(model.shapedirs),
    "posedirs": np.asarray(model.posedirs),
    "J_regressor": np.asarray(model.J_regressor),
    "weights": np.asarray(model.weights),
    "kintree_table": np.stack([parents, np.arange(parents.size)]),
    "f": np.asarray(model.faces),
  }
  for key in ("landmark_ids", "foot_ids"):
    ids = getattr(model, key)
    if ids is not None:
      arrays[key] = np.asarray(ids, dtype=np.int64)
  atomic_write(target, lambda f: np.savez_compressed(f, **arrays))


_MODEL_FIELDS = ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "faces")


def body_model_sha256(model: BodyModel) -> str:
  """Hex sha256 identifying a body model by its arrays (not its name).

  Covers each of ``v_template``, ``shapedirs``, ``posedirs``, ``J_regressor``, ``weights``,
  ``faces`` (name, little-endian dtype, shape, then the C-order bytes) and the parents, so two
  models agree exactly when they pose every body identically. The generator records this in
  ``frappe_synthetic.json``.
  """
  if not isinstance(model, BodyModel):
    raise TypeError(f"model must be a BodyModel, got {type(model).__name__}")
  h = hashlib.sha256()
  for field in _MODEL_FIELDS:
    a = np.asarray(getattr(model, field))
    a = np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<"))
    h.update(f"{field}:{a.dtype.str}:{a.shape};".encode())
    h.update(a.tobytes())
  h.update(f"parents:{tuple(int(p) for p in model.parents)}".encode())
  return h.hexdigest()
