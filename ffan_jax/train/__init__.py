"""Training: the loop (`trainer`), the registry of each stage's steps (`stages`) and FFAN's steps
(`steps`), what a step does to a batch (`batches`), losses, data parallelism (`parallel`), run
directories (`runs`), whole experiments (`experiment`), bundles (`bundle`), the validation
flow errors (`flow_eval`, `goal_eval`), curves (`plot`) and the training-throughput benchmark
(`bench`)."""
