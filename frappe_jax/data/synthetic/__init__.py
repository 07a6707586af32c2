"""The synthetic MotionPRO generator (``frappe-jax synth``): subjects, motions, pressure physics.

``generate`` writes datasets in the release layout (``generate_dataset``, ``generate_sequence``,
subjects); ``motions`` is the motion library (a ``@motion`` registry, ``MOTIONS``); ``physics``
holds the ground reaction, the centre of pressure at the zero moment point and the sensor model.
Everything it writes is labelled synthetic (``frappe_synthetic.json``).
"""

from . import motions, physics
from .generate import (
  CHUNK,
  FPS,
  GENERATOR_VERSION,
  Subject,
  generate_dataset,
  generate_sequence,
  sample_subject,
  subject_betas,
)
from .motions import MOTIONS

__all__ = [
  "CHUNK",
  "FPS",
  "GENERATOR_VERSION",
  "MOTIONS",
  "Subject",
  "generate_dataset",
  "generate_sequence",
  "motions",
  "physics",
  "sample_subject",
  "subject_betas",
]
