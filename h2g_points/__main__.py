import sys

from h2g_points.cli import main

sys.exit(main())
