"""plen_locate."""
