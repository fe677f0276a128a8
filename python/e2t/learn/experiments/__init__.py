"""The benchmark's experiments, one TOML file per network x task (`e2t train --list`)."""
