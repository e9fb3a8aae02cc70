"""Sub-commands of the `focus-rs` command line (see `focus_rs.cli`)."""
