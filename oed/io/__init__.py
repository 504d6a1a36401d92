"""What crosses the process's edge: result files written atomically and strict JSON (`storage`), one run
per folder with its manifest and lock (`runs`), the user cache folder (`cache`), stopping cleanly on Ctrl-C
or SIGTERM (`interrupt`), and the progress bar of many tasks (`progress`)."""
