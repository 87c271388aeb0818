"""Recipe files shipped with lerobot-wcm: `lerobot-wcm recipe <name>` runs recipes/<name>.toml."""
