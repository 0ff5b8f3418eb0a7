import sys

from reftri.cli import main

sys.exit(main())
