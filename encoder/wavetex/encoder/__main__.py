"""``python -m wavetex.encoder`` is the ``wavetex`` command."""

import sys

from wavetex.encoder.cli import main

sys.exit(main())
