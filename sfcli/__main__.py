from sfcli.cli import main

main()
