"""Applications on top of the library (a top layer, beside the CLI): ``quickstart`` (the README's
main job) and ``body_report`` (``frappe-jax body``)."""

from .body_report import body_report
from .quickstart import load_report as load_quickstart
from .quickstart import quickstart

__all__ = ["body_report", "load_quickstart", "quickstart"]
