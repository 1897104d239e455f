"""asmcheck: the command-line interface over the recorder, analysis and review packages."""
