from skelgen4d.flows.cli import main

main()
