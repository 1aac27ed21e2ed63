import sys

from liphys.cli import main

sys.exit(main())
