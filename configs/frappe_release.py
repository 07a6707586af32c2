"""FRAPPE exactly as the authors' released code builds and trains it (the published numbers' model).

Every switch of ``models.model_config`` at the release's value, and its training and evaluation
protocol, on top of ``frappe`` (the paper-text model). The README's "frappe vs frappe_release"
table gives the reason for each difference. Not the release: the project's masking of padded
frames (GRU, BatchNorm, attention keys, losses), its training-set mean initial pose (the release
starts from SPIN's mean pose and zero translation; an imported checkpoint carries its own), its
participant split, and BatchNorm / windows-attention statistics over the global batch (the
release's are per GPU, 16 windows each on 4 GPUs). At published size the model has the
release's 200,314,973 parameters. Set ``model.encoder_init`` to a downloaded torchvision
ResNet-18 state dict to start the pressure encoder from ImageNet weights as the release does.
"""

from frappe_jax.configs import frappe

RELEASE_MODEL = dict(
  temporal="release",
  shared_self_attention=True,
  attention_axis="windows",
  ffn_activation="gelu",
  ffn_dropout=0.1,
  fusion_norm=False,
  regressor_activation=None,
  estimate_shape=True,
  stem_padding=0,
)
RELEASE_RHO = {"trans": "huber", "joints3d": "huber", "proj2d": "huber"}  # smooth L1, beta 1


def release_protocol(config):
  """``config`` with the release's model switches, losses, schedule cadence and data order."""
  # The release's GRU has D per direction (the paper-text LSAM's: D / 2).
  config.model.update(RELEASE_MODEL, gru_hidden=config.model.feature_dim)
  config.loss.rho.update(RELEASE_RHO)
  config.loss.pose_representation = "axis_angle"
  config.optim.plateau_every = "epoch"
  config.data.shuffle = False
  config.data.eval_stride = 20
  return config


def get_config(size: str = "published"):
  return release_protocol(frappe.get_config(size))
