from sfcli_runtime.cli import main

main()
