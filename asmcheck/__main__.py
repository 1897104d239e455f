from asmcheck.cli import main

main()
