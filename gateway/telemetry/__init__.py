"""What the daemon tells the world: MQTT events and retained topics (`publish`, `payloads`),
Home Assistant discovery (`discovery`), the Prometheus series (`metrics`), its log lines
and journald (`logs`).
"""
