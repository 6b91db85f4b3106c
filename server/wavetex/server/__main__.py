"""``python -m wavetex.server``: the same as ``wavetex serve``.

Run this way (not ``-m wavetex.server.cli``), encoder processes skip re-importing the main
module: multiprocessing leaves a ``__main__`` module alone.
"""

import sys

from wavetex.server.cli import serve_main

if __name__ == "__main__":
    sys.exit(serve_main(sys.argv[1:]))
