"""The web demo from a checkout: ``python app/demo.py [FLAGS]`` is ``gats-mm demo [FLAGS]``.

The page and its handlers are :mod:`gats_mm.demo`, inside the package, so an installed wheel
serves it too.
"""

import sys

from gats_mm.cli import main

if __name__ == "__main__":
    sys.exit(main(["demo", *sys.argv[1:]]))
