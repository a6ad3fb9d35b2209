"""Training helpers, policy networks and export for learned WSP controllers."""
