"""bevpf application layer: the `bevpf` command line and (later) the web console."""
