"""The human perception study: image pairs, the web app that collects choices, analysis."""
