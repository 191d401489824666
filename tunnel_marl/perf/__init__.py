"""Performance measurement: simulation throughput (:mod:`tunnel_marl.perf.throughput`, ``tunnel-marl
bench``) and training throughput (:mod:`tunnel_marl.perf.training_throughput`, ``bench --training``)."""
