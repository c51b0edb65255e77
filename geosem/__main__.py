import sys

from geosem.cli import main

sys.exit(main())
