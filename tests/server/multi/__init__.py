"""Several stations of one installation: real servers on one real PostgreSQL (issue 16)."""
