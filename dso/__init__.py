"""DSO: black-start plan, switching sequence and grid (re)connection orchestration."""
