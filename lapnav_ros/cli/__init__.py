"""``lapnav`` sub-commands: one module per command, each defining COMMAND, HELP, add_arguments(p), run(args)."""
