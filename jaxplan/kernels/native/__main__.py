"""``python -m jaxplan.kernels.native``: build the native CPU kernels (``make install`` runs it)."""

import subprocess
import sys

from jaxplan.kernels import _native

try:
    for built in _native.build():
        print(f"built {built}")
except (OSError, subprocess.CalledProcessError) as e:
    print(f"jaxplan: native kernel build failed ({e}); the XLA forms (and the C backend's Python callback) will be used", file=sys.stderr)
    sys.exit(1)
