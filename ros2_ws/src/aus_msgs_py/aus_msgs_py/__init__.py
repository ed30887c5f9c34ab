"""AUS message contract (see issue 3)."""
