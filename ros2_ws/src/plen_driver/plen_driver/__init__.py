"""plen_driver."""
