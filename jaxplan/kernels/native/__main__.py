"""``python -m jaxplan.kernels.native``: build the native CPU kernels (``make install`` runs it)."""

import subprocess
import sys

from jaxplan.kernels import _native

try:
    print(f"built {_native.build()}")
except (OSError, subprocess.CalledProcessError) as e:
    print(f"jaxplan: native kernel build failed ({e}); the XLA backward will be used", file=sys.stderr)
    sys.exit(1)
