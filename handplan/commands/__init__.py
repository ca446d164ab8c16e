"""One module per `handplan` subcommand (see `handplan.cli`)."""
