"""zenoh_link."""
