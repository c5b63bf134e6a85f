import sys

from ruinkit.cli import main

sys.exit(main())
