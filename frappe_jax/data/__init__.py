"""Data: the MotionPRO reader and ``prepare`` (a middle unit: imports body, mat and render only).

``find_sequences`` / ``read_sequence`` read and validate the raw layout of DESIGN.md §2.1-2.2;
``prepare`` converts it once into the memory-mappable prepared form of interfaces.md.
"""

from .convert import prepare
from .motionpro import (
  CONTACT_JOINTS,
  REPAIRS,
  Sequence,
  SequencePath,
  find_sequences,
  read_sequence,
  split_subjects,
)
