"""One module per command: compute(...) -> a result dataclass, write(result, folder), main(**options)."""
