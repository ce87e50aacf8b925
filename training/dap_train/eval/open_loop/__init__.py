"""Open-loop evaluation on logged scenes: the metrics (metrics), the independent check of the Rust
scorer (score_check), steering diagnostics (steering) and the scores of a run record (scoring)."""
