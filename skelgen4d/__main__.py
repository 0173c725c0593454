from skelgen4d.flows.cli import run

run()
