"""``proxgate cancel``: see proxgate/goal.py."""

from proxgate.goal import add_cancel_arguments as add_arguments
from proxgate.goal import run_cancel as run

__all__ = ["add_arguments", "run"]
