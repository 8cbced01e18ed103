"""`python -m hoap2_mjx` = the `hoap2-mjx` command line."""

from hoap2_mjx.cli import main

main(prog_name="hoap2-mjx")
