"""The query and audit API (issue 7)."""
