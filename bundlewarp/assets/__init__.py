"""Robot descriptions shipped with the package (no network at run time)."""
