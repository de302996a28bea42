"""Planning tasks (filled in by issue 5 work)."""
