import sys

from jaxplan.cli import main

sys.exit(main())
