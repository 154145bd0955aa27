"""slicerd's runtime: config, CLI, and (later) watcher, job store and serial host."""
