"""Settings, database and security plumbing of the planning service."""
