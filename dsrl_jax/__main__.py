import sys

from dsrl_jax.cli import main

sys.exit(main())
