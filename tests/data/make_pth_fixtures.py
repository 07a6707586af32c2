"""Writes the committed ``.pth`` fixtures of tests/test_motionpro.py; run once, with torch.

``python tests/data/make_pth_fixtures.py`` (needs ``pip install torch==2.13.0``; the tests never
import torch). Values are closed-form so the tests can check them without this script:

- ``feature_hrnet_8x16.pth``: ``torch.save`` of a float32 ``(8, 16)`` tensor,
  ``value[t, f] = 0.25 * (16 t + f) - 3``, like MotionPRO's ``feature_hrnet.pth`` (T, 2048).
- ``strided.pth``: a dict sharing one float64 storage ``base = arange(24).reshape(4, 6)``:
  ``"t"`` = ``base.T`` (strides (1, 6)), ``"col"`` = ``base[1:3, 2]`` (offset 8, stride 6), and
  ``"ids"`` = int64 ``[5, -1, 7]``.
- ``malicious.pth``: a hand-made zip in the same layout whose ``data.pkl`` calls
  ``os.system("touch frappe_pth_pwned")`` when unpickled by an unrestricted unpickler.
"""

import pathlib
import zipfile

import torch

HERE = pathlib.Path(__file__).resolve().parent


def main():
  features = torch.arange(128, dtype=torch.float32).reshape(8, 16) * 0.25 - 3
  torch.save(features, HERE / "feature_hrnet_8x16.pth")
  base = torch.arange(24, dtype=torch.float64).reshape(4, 6)
  ids = torch.tensor([5, -1, 7], dtype=torch.int64)
  torch.save({"t": base.T, "col": base[1:3, 2], "ids": ids}, HERE / "strided.pth")
  # Protocol-0 text: GLOBAL os.system, a MARK, the command string, TUPLE, REDUCE, STOP.
  payload = b"cos\nsystem\n(S'touch frappe_pth_pwned'\ntR."
  with zipfile.ZipFile(HERE / "malicious.pth", "w") as z:
    z.writestr("malicious/data.pkl", payload)
    z.writestr("malicious/byteorder", "little")
    z.writestr("malicious/data/0", b"\0" * 4)
    z.writestr("malicious/version", "3\n")


if __name__ == "__main__":
  main()
