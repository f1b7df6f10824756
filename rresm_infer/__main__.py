"""``python -m rresm_infer`` = the ``rresm-infer`` command."""
from .cli import main

main(prog_name="rresm-infer")
