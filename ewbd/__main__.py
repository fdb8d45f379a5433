from ewbd.cli import entry

entry()
