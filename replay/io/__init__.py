"""Reading recorded sessions (MCAP), complete, truncated or recovered."""
