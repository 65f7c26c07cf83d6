"""Files: QTM TSV exports, label files, MCAP recordings, and the embedded default recording (package data)."""
