import sys

from artjax.cli import main

sys.exit(main())
