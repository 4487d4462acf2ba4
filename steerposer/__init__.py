"""SteerPoser's shared plumbing: settings, the Zenoh bus, the CLI."""
