"""``python -m torchseg`` is ``python -m torchseg.run``."""

import sys

from .run import main

sys.exit(main())
