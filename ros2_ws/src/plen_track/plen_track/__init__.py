"""plen_track."""
