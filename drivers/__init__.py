"""Field drivers: sockets, buses and brokers."""
