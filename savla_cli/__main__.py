from savla_cli.cli import main

main()
