import sys

from ffan_jax.cli import main

sys.exit(main())
