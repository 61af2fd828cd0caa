"""``python -m refu_viewer``: the same as the ``refu-view`` command."""

from refu_viewer.cli import run

run()
