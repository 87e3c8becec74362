# Seconds: two short routes, one process.
benchmark: smoke
policy: expert
workers: 1
