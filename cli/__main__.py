"""python -m ccert"""

import sys

from ccert.cli import main

sys.exit(main())
