"""The ``frappe-jax`` command line.

Subcommands:
  quickstart     the main job: synthetic data -> train pressure-only and FRAPPE -> paper tables
  reproduce      a paper table (pressure, fusion, ablation, release) with seeds, beside the
                 published numbers, with a verdict per claim
  train          train a config (``--config NAME_OR_PATH``) in a work directory
  eval           evaluate a trained work directory against the baselines B1-B3
  body           report on a body model: size, volume, masses, centre of mass, speed
  convert-smpl   convert a licensed SMPL .pkl (or smplx .npz) into frappe_jax's .npz
  synth          write a synthetic dataset in the MotionPRO layout (labelled synthetic)
  prepare        convert a MotionPRO-layout dataset once into the memory-mappable training form
  label-contacts write contact.npy (the paper's contact rule) into every sequence folder
  check-geometry which mat placement fits a dataset's SMPL fits (median foot-to-load distance)
  features       per-frame image features of a recording (CLIFF's HRNet-W48, as the release's)
  import-torch   a work directory from a checkpoint of the authors' PyTorch release
  humanoid       the humanoid table (MuJoCo) of a trained run, the ground truth and B1
  predict        a trained run on recordings without ground truth: pred_smpl.npz (+ animations)

The speed settings (docs/design.md#speed-settings) are applied before JAX is imported.

Exit status: 0 done; 2 a bad argument, input or state (one line on stderr says which); 3 a
training run failed (its parameters or too many of its steps were not finite); 130 / 143
``train`` stopped by SIGINT / SIGTERM after saving a checkpoint of its current step
(``--resume`` continues it).
"""

import argparse
import contextlib
import importlib.metadata
import math
import os
import re
import signal
import sys
import time

from frappe_jax import _env

_env.apply_speed_settings()

import jax  # noqa: E402

from frappe_jax import _files, body, data, mat, models, train, vision  # noqa: E402
from frappe_jax._pickle import load_npy, read_json  # noqa: E402
from frappe_jax.apps import body_report, quickstart  # noqa: E402
from frappe_jax.apps.body_report import WINDOW_BATCH  # noqa: E402
from frappe_jax.apps.reproduce import TABLES as REPRODUCE_TABLES  # noqa: E402
from frappe_jax.apps.reproduce import reproduce  # noqa: E402
from frappe_jax.configs import quickstart as quickstart_experiment  # noqa: E402
from frappe_jax.configs import reproduce as reproduce_experiment  # noqa: E402
from frappe_jax.data import synthetic  # noqa: E402
from frappe_jax.train import compiles  # noqa: E402
from frappe_jax.train.logs import Progress  # noqa: E402
from frappe_jax.train.loop import workdir_lock  # noqa: E402


def cmd_quickstart(args):
  quickstart(size=args.size, workdir=args.workdir)


def cmd_reproduce(args):
  reproduce(
    args.table,
    args.data,
    args.workdir,
    size=args.size,
    steps=args.steps,
    seeds=args.seeds,
    jobs=args.jobs,
  )


def _prepared(path, workdir, config) -> str:
  """``--data`` (or the config's data) as a prepared dataset: a raw root is prepared first."""
  return train.prepare_if_raw(
    path or config.data.path,
    workdir,
    body_model=train.load_body(config.body_model),
    geometry=config.data.geometry,
    layout=config.data.layout,
  )


def cmd_train(args):
  if args.seeds < 1:
    raise ValueError(f"--seeds must be >= 1, got {args.seeds}")
  together = args.seeds > 1
  if args.config is None:
    if not args.resume:
      raise ValueError("train needs --config NAME_OR_PATH (or --resume in an existing --workdir)")
    first = train.stored_seeds(args.workdir, args.seeds)[0] if together else args.workdir
    config = train.stored_config(first)
  else:
    config = train.load_config(args.config)
  config = train.apply_overrides(config, args.set)
  train.validate_config(config)
  args.run_config = config  # for the out-of-memory message
  train.initialize_distributed(config)
  with workdir_lock(args.workdir):  # from before a raw root is prepared into it
    data = _prepared(args.data, args.workdir, config)
    if together:
      configs = train.seed_configs(config, args.seeds)
      results = train.train_seeds(
        configs, train.seed_workdirs(args.workdir, configs), data=data, resume=args.resume
      )
    else:
      results = [train.train(config, args.workdir, data=data, resume=args.resume)]
  for result in results:
    final = result.final or {}
    shown = {k: v for k, v in final.items() if k.startswith("val/") and v is not None}
    print(
      f"trained {result.steps} steps in {result.seconds:.1f} s -> {result.workdir}"
      f" (best step {result.best_step})"
    )
    print("  " + ", ".join(f"{k} {v:.4g}" for k, v in shown.items()))


def cmd_eval(args):
  config = train.stored_config(args.workdir)
  args.run_config = config
  train.initialize_distributed(config)
  data = _prepared(args.data, args.workdir, config) if args.data else None
  train.evaluate_workdir(
    args.workdir,
    data=data,
    checkpoint=args.checkpoint,
    figures=not args.no_figures,
    sequences=args.sequence,
  )


def cmd_body(args):
  body_report(train.load_body(args.model), batch=args.batch, runs=args.runs)


def cmd_convert_smpl(args):
  model = body.load_body_model(args.input, num_betas=args.num_betas)
  body.save_body_model(model, args.output)
  print(
    f"wrote {args.output}: {model.num_vertices} vertices, {model.num_betas} betas (from {args.input})"
  )


def parse_geometry(text):
  """A preset name, or ``ROWSxCOLS@CELL`` (cell in metres) for a mat centred on the origin."""
  if text is None or text in mat.PRESETS:
    return text
  try:
    shape, cell = text.split("@")
    rows, cols = (int(n) for n in shape.lower().split("x"))
    return mat.centered_geometry(rows, cols, float(cell))
  except ValueError:
    raise ValueError(
      f"--geometry must be one of {sorted(mat.PRESETS)} or ROWSxCOLS@CELL (e.g. 40x30@0.05), got {text!r}"
    ) from None


def cmd_synth(args):
  t0 = time.perf_counter()
  if not (math.isfinite(args.seconds) and args.seconds > 0):
    raise ValueError(
      f"--seconds must be a finite number > 0 (the length of each sequence, s), "
      f"got {args.seconds:g}"
    )
  motions = (
    None if args.motions is None else [m.strip() for m in args.motions.split(",") if m.strip()]
  )
  total = args.subjects * len(synthetic.MOTIONS if motions is None else motions)
  progress = Progress(total, label="synth", unit="sequences")
  progress.update(0)
  summary = synthetic.generate_dataset(
    args.out,
    num_subjects=args.subjects,
    seconds=args.seconds,
    motions=motions,
    seed=args.seed,
    geometry=parse_geometry(args.geometry) or mat.DEFAULT_GEOMETRY,
    body_model=train.load_body(args.model),
    frames=not args.no_frames,
    features=not args.no_features,
    force=args.force,
    progress=progress.update,
  )
  progress.close()
  n_seq = len(summary.get("sequences", []))
  print(
    f"wrote a SYNTHETIC dataset to {args.out}: {args.subjects} subjects, {n_seq} sequences of "
    f"{args.seconds:g} s ({time.perf_counter() - t0:.1f} s)"
  )


def cmd_prepare(args):
  with _files.exclusive(args.out, what="prepare --out", hint="wait for it to finish"):
    model = train.load_body(args.model)
    summary = data.prepare(
      args.data,
      args.out,
      body_model=model,
      geometry=parse_geometry(args.geometry),
      layout=args.layout,
      repair=args.repair,
      allow_model_mismatch=args.allow_model_mismatch,
    )
  label = " (SYNTHETIC)" if summary["synthetic"] else ""
  print(
    f"prepared {summary['frames']} frames in {summary['sequences']} sequences{label} -> {args.out}"
  )
  print(
    f"  split: {summary['train_sequences']} train ({summary['train_frames']} frames), "
    f"{summary['val_sequences']} val ({summary['val_frames']} frames)"
  )
  dev = summary["max_keypoint_deviation_m"]
  if dev is not None:
    print(
      f"  ground-truth joints recomputed with {model.name!r}: largest deviation from "
      f"keypoints.npy {dev * 1000:.2f} mm ({summary['worst_sequence']})"
    )
  if summary["unchecked"]:
    print(f"  {len(summary['unchecked'])} sequences have no keypoints.npy to cross-check")
  derived = sum(bool(files) for files in summary["derived"].values())
  if derived:
    print(f"  {derived} sequences without contact.npy: labels derived with the contact rule")
  if summary["model_mismatch"]:
    print(f"  WARNING: the data were not made with {model.name!r}; every table will say so")
  print(f"  {summary['seconds']:.1f} s")


def cmd_label_contacts(args):
  result = data.label_contacts(
    args.root,
    body_model=train.load_body(args.model),
    geometry=parse_geometry(args.geometry),
    repair=args.repair,
    force=args.force,
    allow_model_mismatch=args.allow_model_mismatch,
  )
  print(
    f"wrote {len(result['written'])} contact.npy files under {args.root}"
    + (f", kept {len(result['kept'])} (--force replaces them)" if result["kept"] else "")
  )


def cmd_check_geometry(args):
  geometries = None if not args.geometry else [parse_geometry(g) for g in args.geometry]
  data.check_geometry(
    args.root,
    geometries,
    body_model=train.load_body(args.model),
    repair=args.repair,
    allow_model_mismatch=args.allow_model_mismatch,
  )


def cmd_features(args):
  t0 = time.perf_counter()
  boxes = vision.read_boxes(args.boxes)
  try:
    frames = vision.open_frames(args.video)
  except ImportError as e:
    raise ValueError(str(e)) from e
  if frames.count is not None and frames.count != len(boxes):
    raise ValueError(
      f"{frames.source} has {frames.count} frames but {args.boxes} has {len(boxes)} boxes "
      "(one box per frame)"
    )
  model, variables = vision.import_hrnet(args.weights)
  progress = Progress(len(boxes), label="features", unit="frames")
  features = vision.extract_features(
    frames,
    boxes,
    model,
    variables,
    batch_size=args.batch,
    progress=progress.update,
    source=frames.source,
  )
  progress.close()
  vision.save_features(args.out, features)
  print(
    f"wrote {args.out}: {features.shape[0]} x {features.shape[1]} float32 features of "
    f"{frames.source} ({time.perf_counter() - t0:.1f} s)"
  )


def cmd_import_torch(args):
  config = train.apply_overrides(train.load_config(args.config), args.set)
  if config.model.temporal != "release":
    raise ValueError(
      f"--config {args.config} is not the release's network (model.temporal is "
      f"{config.model.temporal!r}); use frappe_release or pressure_release"
    )
  config.model, variables = models.import_torch_state_dict(args.checkpoint, config.model)
  optimizer = train.make_optimizer(config.optim, config.train.num_steps, variables["params"])
  state = train.create_state(variables, optimizer, loss_weights=config.loss.weights)
  # The run's files go inside --workdir: a link there leading out is refused, not written through.
  for name in ("config.json", "checkpoints"):
    _files.check_inside(os.path.join(args.workdir, name), args.workdir)
  os.makedirs(args.workdir, exist_ok=True)
  with train.Checkpoints(args.workdir, config.train.best_metric, config.train.keep_best) as saved:
    if saved.steps():
      raise ValueError(f"{args.workdir} already holds checkpoints; use another --workdir")
    train.save_config(config, args.workdir)
    saved.save(0, state)
  count = models.param_counts(variables["params"])["total"]
  print(
    f"imported {count:,d} parameters of {args.checkpoint} as step 0 of {args.workdir} "
    f"({config.model.kind}, {args.config}); evaluate it with: frappe-jax eval --workdir "
    f"{args.workdir} --data DATA"
  )


def cmd_humanoid(args):
  from frappe_jax import humanoid

  try:
    humanoid.mujoco_module()
  except ImportError as e:
    raise ValueError(str(e)) from None
  config = train.stored_config(args.workdir)
  data = _prepared(args.data, args.workdir, config) if args.data else None
  humanoid.humanoid_workdir(
    args.workdir, data=data, checkpoint=args.checkpoint, support_mode=args.support_mode
  )


def _repair_argument(p) -> None:
  p.add_argument(
    "--repair",
    choices=[r for r in data.REPAIRS if r],
    default=None,
    help="when smpl.npy is one frame short: drop-last pairs pressure frame f with pose frame f "
    "and drops the last pressure frame (the release's training reader); duplicate-first "
    "duplicates pose frame 0 (the release's contact-label script) (default: none; such a sequence "
    "is an error)",
  )


def parse_betas(text):
  """``--betas``: up to 10 comma-separated numbers, or a .npy / .json file holding them."""
  if text is None:
    return None
  if text.endswith((".npy", ".json")):
    values = read_json(text) if text.endswith(".json") else load_npy(text, field="betas")
  else:
    try:
      values = [float(v) for v in text.split(",")]
    except ValueError:
      raise ValueError(
        f"--betas must be up to 10 comma-separated numbers or a .npy / .json file, got {text!r}"
      ) from None
  return values


def cmd_predict(args):
  from frappe_jax import predict

  summary = predict.predict(
    args.workdir,
    args.data,
    args.out,
    checkpoint=args.checkpoint,
    betas=parse_betas(args.betas),
    render=args.render,
    render_stride=args.render_stride,
  )
  print(
    f"predicted {len(summary['sequences'])} sequences with {args.workdir} (step "
    f"{summary['step']}) -> {args.out}"
  )


class _HelpFormatter(argparse.HelpFormatter):
  """Ends every option's help with its default, unless the text already states one.

  Flags (no value), required options and options whose default is None (their text says what
  happens then) are left as written; tests/test_cli_help.py checks that every option is covered.
  """

  def _get_help_string(self, action):
    text = action.help or ""
    if (
      "(default" in text
      or action.required
      or not action.option_strings
      or action.nargs == 0
      or action.default in (None, argparse.SUPPRESS)
    ):
      return text
    return f"{text} (default: %(default)s)".lstrip()


class _Parser(argparse.ArgumentParser):
  """``ArgumentParser`` with ``_HelpFormatter``; subparsers inherit the class, so every
  subcommand gets it."""

  def __init__(self, *args, **kwargs):
    kwargs.setdefault("formatter_class", _HelpFormatter)
    super().__init__(*args, **kwargs)


def _geometry_help(default):
  presets = ", ".join(
    f"{name} ({g.rows}x{g.cols}@{g.cell:g})" for name, g in sorted(mat.PRESETS.items())
  )
  return (
    f"mat: a preset ({presets}) or ROWSxCOLS@CELL, cell in metres, e.g. 40x30@0.05 "
    f"(default: {default})"
  )


def _version() -> str:
  try:
    return importlib.metadata.version("frappe_jax")
  except importlib.metadata.PackageNotFoundError:
    return "unknown (not installed)"


def build_parser() -> argparse.ArgumentParser:
  parser = _Parser(prog="frappe-jax", description=__doc__.split("\n")[0])
  parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
  sub = parser.add_subparsers(dest="command", required=True)
  p = sub.add_parser("quickstart", help="the main job on the built-in defaults")
  p.add_argument(
    "--size",
    choices=list(quickstart_experiment.SIZES),
    default="default",
    help="'default' is the README's run (~6 min on 2 CPU cores), 'notebook' a shorter one, "
    "'smoke' tiny models, a check that everything runs",
  )
  p.add_argument(
    "--workdir",
    default=None,
    help="where data, runs and reports go (default: a new temporary directory)",
  )
  p.set_defaults(fn=cmd_quickstart)
  p = sub.add_parser(
    "reproduce", help="a paper table with seeds beside the published numbers, claim by claim"
  )
  p.add_argument(
    "table",
    metavar="TABLE",
    help=f"which table: {', '.join(REPRODUCE_TABLES)}",
  )
  p.add_argument("--data", required=True, help="a prepared dataset or a raw MotionPRO-layout root")
  p.add_argument(
    "--workdir",
    required=True,
    help="runs (runs/<row>-s<seed>), the prepared data and <TABLE>.md / .json go here; "
    "finished runs in it are reused, interrupted ones resumed",
  )
  p.add_argument(
    "--size",
    choices=list(reproduce_experiment.SIZES),
    default="small",
    help="'smoke' tiny models (a check), 'small' the quickstart's models and short-run "
    "training, 'published' the published setup",
  )
  p.add_argument(
    "--steps",
    type=int,
    default=None,
    help="training steps per run (default: the size's: "
    + ", ".join(f"{k} {v or 'as its config'}" for k, v in reproduce_experiment.SIZES.items())
    + ")",
  )
  p.add_argument("--seeds", type=int, default=3, help="seeds per row (0 .. SEEDS-1)")
  p.add_argument(
    "--jobs",
    type=int,
    default=2,
    help="rows trained at once, one process each, its seeds together (1 on a GPU)",
  )
  p.set_defaults(fn=cmd_reproduce)
  p = sub.add_parser("train", help="train a config in a work directory")
  p.add_argument(
    "--config",
    default=None,
    help=f"a config name ({', '.join(train.config_names())}) or a .py file with "
    "get_config(); NAME:ARG passes ARG to get_config (default: the stored config.json of "
    "--workdir with --resume; required otherwise)",
  )
  p.add_argument("--workdir", required=True, help="checkpoints, logs and config.json go here")
  p.add_argument(
    "--data",
    default=None,
    help="a prepared dataset or a raw MotionPRO-layout root (default: the config's)",
  )
  p.add_argument(
    "--resume",
    action="store_true",
    help="continue from the latest complete checkpoint in --workdir",
  )
  p.add_argument(
    "--set",
    action="append",
    default=[],
    metavar="KEY=VALUE",
    help="override a config field, e.g. --set train.num_steps=1000 (repeatable; default: no "
    "overrides)",
  )
  p.add_argument(
    "--seeds",
    type=int,
    default=1,
    help="train K seeds together in one compiled program (train.seed and data.seed raised by "
    "0 .. K-1), each in --workdir/s<train.seed>, an ordinary run (default: 1, in --workdir)",
  )
  p.set_defaults(fn=cmd_train)
  p = sub.add_parser("eval", help="evaluate a trained work directory and the baselines B1-B3")
  p.add_argument("--workdir", required=True, help="a trained work directory")
  p.add_argument("--data", default=None, help="the dataset (default: the one it was trained on)")
  p.add_argument(
    "--checkpoint",
    default="best",
    help="best (by the config's train.best_metric), latest, or a step number",
  )
  p.add_argument("--no-figures", action="store_true", help="skip the PNGs")
  p.add_argument(
    "--sequence",
    action="append",
    default=None,
    metavar="NAME",
    help="draw only this validation sequence, e.g. S06/synth/walk (repeatable) "
    "(default: every validation sequence)",
  )
  p.set_defaults(fn=cmd_eval)
  p = sub.add_parser("body", help="report on a body model")
  p.add_argument("--model", default=None, help="SMPL .pkl / .npz (default: the built-in model)")
  p.add_argument("--batch", type=int, default=WINDOW_BATCH, help="frames per timed batch")
  p.add_argument(
    "--runs", type=int, default=5, help="timed runs per speed figure (their median is shown)"
  )
  p.set_defaults(fn=cmd_body)
  p = sub.add_parser("convert-smpl", help="convert an SMPL .pkl or smplx .npz into our .npz")
  p.add_argument("input", help="SMPL .pkl (e.g. SMPL_NEUTRAL.pkl) or smplx .npz")
  p.add_argument("output", help="target .npz (written atomically)")
  p.add_argument("--num-betas", type=int, default=10, help="shape coefficients to keep")
  p.set_defaults(fn=cmd_convert_smpl)
  p = sub.add_parser("synth", help="write a synthetic dataset in the MotionPRO layout")
  p.add_argument("--out", required=True, help="the dataset root to write")
  p.add_argument(
    "--subjects", type=int, default=6, help="participants (split 5 : 1 train : validation)"
  )
  p.add_argument(
    "--seconds", type=float, default=60.0, help="length of each sequence in seconds (30 fps)"
  )
  p.add_argument(
    "--motions",
    default=None,
    help=f"comma-separated subset of: {', '.join(synthetic.MOTIONS)} (default: all "
    f"{len(synthetic.MOTIONS)}, one sequence each per subject)",
  )
  p.add_argument("--seed", type=int, default=0, help="random seed of the whole dataset")
  p.add_argument("--geometry", default=None, help=_geometry_help(mat.DEFAULT_GEOMETRY))
  p.add_argument("--model", default=None, help="body model file (default: the built-in model)")
  p.add_argument("--no-frames", action="store_true", help="skip frames.npy")
  p.add_argument("--no-features", action="store_true", help="skip feature_hrnet.npy")
  p.add_argument(
    "--force",
    action="store_true",
    help="replace an earlier synthetic dataset at --out: deletes only what an earlier synth "
    "wrote there (its frappe_synthetic.json lists it) and refuses, naming them, when --out holds "
    "anything else (any other non-empty folder is refused)",
  )
  p.set_defaults(fn=cmd_synth)
  p = sub.add_parser("prepare", help="convert a MotionPRO-layout dataset into the training form")
  p.add_argument("--data", required=True, help="the raw dataset root (sequence folders below it)")
  p.add_argument("--out", required=True, help="the prepared dataset directory")
  p.add_argument("--model", default=None, help="SMPL .pkl / .npz (default: the built-in model)")
  p.add_argument(
    "--geometry",
    default=None,
    help=_geometry_help(f"as recorded in the data, else {mat.DEFAULT_GEOMETRY}"),
  )
  p.add_argument(
    "--layout",
    choices=list(data.LAYOUTS),
    default="auto",
    help="which path level is the participant (auto: the level whose names are not dates)",
  )
  _repair_argument(p)
  p.add_argument(
    "--allow-model-mismatch",
    action="store_true",
    help="prepare even when the data were made with another body model (labelled)",
  )
  p.set_defaults(fn=cmd_prepare)
  p = sub.add_parser(
    "label-contacts", help="write contact.npy (the paper's contact rule) into every sequence folder"
  )
  p.add_argument("root", help="the raw dataset root (folders with pressure.npz and smpl.npy)")
  p.add_argument("--model", default=None, help="SMPL .pkl / .npz (default: the built-in model)")
  p.add_argument(
    "--geometry", default=None, help="mat preset (default: as recorded, else motionpro_paper)"
  )
  _repair_argument(p)
  p.add_argument("--force", action="store_true", help="replace existing contact.npy files")
  p.add_argument("--allow-model-mismatch", action="store_true", help="as for prepare")
  p.set_defaults(fn=cmd_label_contacts)
  p = sub.add_parser(
    "check-geometry", help="which mat placement fits the data (feet over loaded cells)"
  )
  p.add_argument("root", help="the raw dataset root (folders with pressure.npz and smpl.npy)")
  p.add_argument(
    "--geometry",
    action="append",
    default=[],
    metavar="NAME",
    help="a candidate preset or ROWSxCOLS@CELL (repeatable; default: every preset of the data's "
    "frame shape)",
  )
  p.add_argument("--model", default=None, help="SMPL .pkl / .npz (default: the built-in model)")
  _repair_argument(p)
  p.add_argument("--allow-model-mismatch", action="store_true", help="as for prepare")
  p.set_defaults(fn=cmd_check_geometry)
  p = sub.add_parser(
    "features", help="per-frame HRNet image features of a recording (feature_hrnet.npy)"
  )
  p.add_argument("--video", required=True, help="a video file (needs PyAV) or a folder of images")
  p.add_argument(
    "--boxes",
    required=True,
    help="(T, 4) .npy person boxes x1, y1, x2, y2 per frame (NaN rows: repeat the last box), "
    "or the release's bbox.npy",
  )
  p.add_argument(
    "--weights", required=True, help="CLIFF's hr48-PA43.0_MJE69.0_MVE81.2_3dpw.pt (or an HRNet)"
  )
  p.add_argument("--out", required=True, help="the (T, 2048) float32 .npy (written atomically)")
  p.add_argument("--batch", type=int, default=16, help="frames (crops) per network call")
  p.set_defaults(fn=cmd_features)
  p = sub.add_parser(
    "import-torch", help="a work directory from the authors' PyTorch checkpoint (no torch needed)"
  )
  p.add_argument(
    "checkpoint", help="the release's .pth (its train script's, a bare state dict, DataParallel's)"
  )
  p.add_argument(
    "--config", default="frappe_release", help="frappe_release (default), pressure_release or a .py"
  )
  p.add_argument("--workdir", required=True, help="config.json and checkpoints/0 are written here")
  p.add_argument(
    "--set",
    action="append",
    default=[],
    metavar="KEY=VALUE",
    help="override a config field first, e.g. --set model.feature_dim=1024 (repeatable)",
  )
  p.set_defaults(fn=cmd_import_torch)
  p = sub.add_parser(
    "humanoid", help="the humanoid table (MuJoCo; extra [humanoid]) of a trained work directory"
  )
  p.add_argument("--workdir", required=True, help="a trained work directory")
  p.add_argument("--data", default=None, help="the dataset (default: the one it was trained on)")
  p.add_argument(
    "--checkpoint",
    default="best",
    help="best (by the config's train.best_metric), latest, or a step number",
  )
  p.add_argument(
    "--support-mode",
    choices=["centroid", "outside"],
    default="centroid",
    help="E_com / E_cop: distance to the support polygon's centroid, or outside it",
  )
  p.set_defaults(fn=cmd_humanoid)
  p = sub.add_parser(
    "predict", help="a trained run on recordings without ground truth (pred_smpl.npz per sequence)"
  )
  p.add_argument("--workdir", required=True, help="a trained run")
  p.add_argument(
    "--data",
    required=True,
    help="sequence folders with pressure.npz (and image features for FRAPPE), or one of them",
  )
  p.add_argument("--out", required=True, help="where <sequence>/pred_smpl.npz are written")
  p.add_argument("--checkpoint", default="best", help="best, latest or a step number")
  p.add_argument(
    "--betas",
    default=None,
    help="the shape for sequences without subject.json betas or smpl.npy: up to 10 "
    "comma-separated numbers or a .npy / .json file (default: the neutral shape, warned)",
  )
  p.add_argument(
    "--render",
    nargs="?",
    const="gif",
    default=None,
    choices=["gif", "mp4"],
    help="also write pred.gif (or pred.mp4, needs PyAV) per sequence: pressure and CoP beside "
    "the predicted skeleton (default: no video; --render alone means gif)",
  )
  p.add_argument(
    "--render-stride", type=int, default=1, help="animate every N-th frame (real time is kept)"
  )
  p.set_defaults(fn=cmd_predict)
  return parser


def _memory_text() -> str:
  """What the default device has: its memory limit (accelerators) or the host's RAM (CPU)."""
  device = jax.devices()[0]
  if device.platform == "cpu":
    ram = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    return f"cpu ({ram / 1e9:.1f} GB of RAM)"
  limit = (device.memory_stats() or {}).get("bytes_limit")
  size = "" if limit is None else f", {limit / 1e9:.1f} GB"
  return f"{device.platform} ({device.device_kind}{size})"


def out_of_memory_message(error, config=None) -> str | None:
  """One line for an XLA out-of-memory error (compiling or running), or None for other errors.

  Names the size XLA asked for (from the message, when it says), what the device has, and the
  knobs that shrink a step: the batch, the model size, the mat.
  """
  text = str(error)
  if "RESOURCE_EXHAUSTED" not in text and "out of memory" not in text.lower():
    return None
  asked = re.search(r"(\d{4,})\s*(?:bytes|B\b)", text)
  need = f"XLA asked for {int(asked.group(1)) / 1e9:.1f} GB" if asked else "XLA ran out"
  batch = "" if config is None else f" (now {config.data.batch_size}; memory grows with it)"
  return (
    f"out of memory on {_memory_text()}: {need}. Turn down --set data.batch_size=N{batch}, "
    "the model size (--config pressure_only:small or frappe:small) or the mat (a coarser synth "
    "--geometry, e.g. 40x30@0.05); the README's Training section lists what each config needs"
  )


def host_memory_message(error: MemoryError, args) -> str:
  """One line for a ``MemoryError``: what failed to allocate and the file being read.

  Readers check sizes against the file before allocating (``_pickle``), so this is a last resort:
  the file is the innermost frame's ``path`` or ``source`` that names an existing file, else the
  command's file arguments.
  """
  files = []
  tb = error.__traceback__
  while tb is not None:
    names = tb.tb_frame.f_locals
    for name in ("path", "source"):
      value = names.get(name)
      if isinstance(value, (str, os.PathLike)) and os.path.isfile(value):
        files.append(os.fspath(value))
    tb = tb.tb_next
  if not files:
    files = [
      os.fspath(v)
      for v in vars(args).values()
      if isinstance(v, (str, os.PathLike)) and os.path.isfile(v)
    ]
  reading = f" while reading {files[-1]}" if files else ""
  return (
    f"out of host memory{reading} ({error or 'MemoryError'}): a damaged or hostile file claiming "
    "a huge size, or an input too large for this machine"
  )


def main(argv=None) -> int:
  args = build_parser().parse_args(argv)
  for name in ("batch", "runs"):
    if getattr(args, name, 1) < 1:
      print(f"frappe-jax: error: --{name} must be at least 1", file=sys.stderr)
      return 2
  # The commands that compile models say, once, what compiling cost them (issue 27).
  counted = args.fn in (cmd_train, cmd_quickstart, cmd_reproduce, cmd_predict)
  try:
    with compiles.reported(print) if counted else contextlib.nullcontext():
      args.fn(args)
  except train.TrainingInterrupted as e:
    print(f"frappe-jax: {e}", file=sys.stderr)
    return 128 + e.signum
  except KeyboardInterrupt:
    print("frappe-jax: interrupted", file=sys.stderr)
    return 128 + signal.SIGINT
  except train.TrainingFailed as e:
    print(f"frappe-jax: error: {e}", file=sys.stderr)
    return 3
  except (ValueError, OSError) as e:
    print(f"frappe-jax: error: {e}", file=sys.stderr)
    return 2
  except MemoryError as e:
    print(f"frappe-jax: error: {host_memory_message(e, args)}", file=sys.stderr)
    return 2
  except jax.errors.JaxRuntimeError as e:
    message = out_of_memory_message(e, getattr(args, "run_config", None))
    if message is None:
      raise
    print(f"frappe-jax: error: {message}", file=sys.stderr)
    return 2
  return 0


if __name__ == "__main__":
  sys.exit(main())
