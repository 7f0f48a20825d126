from training.cli import cli_main

cli_main()
