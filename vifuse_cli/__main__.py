from vifuse_cli.cli import main

main()
