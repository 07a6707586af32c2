"""Data: the MotionPRO reader and ``prepare`` (a middle unit: imports body, mat and render only).

``find_sequences`` / ``read_sequence`` read and validate the raw layout (docs/data.md), and
``read_recording`` the inputs of a folder without ground truth; ``prepare`` converts a raw root
once into the memory-mappable prepared form; ``label_contacts`` and ``check_geometry`` derive the
release's contact labels and test mat placements against the SMPL fits.
"""

from .convert import derive_contact, incomplete_reason, prepare
from .derive import check_geometry, label_contacts
from .motionpro import (
  CONTACT_JOINTS,
  LAYOUTS,
  REPAIRS,
  Recording,
  Sequence,
  SequencePath,
  detect_layout,
  find_sequences,
  layout_of,
  read_recording,
  read_sequence,
  split_subjects,
)
