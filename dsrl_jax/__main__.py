import sys

from dsrl_jax.experiment.cli import main

sys.exit(main())
