"""``python -m orchestrator`` is the ``formation`` command."""
import sys

from .cli import main

sys.exit(main())
