"""One mission's rules in the coordinator: its legs, the feedback law, acceptance, outcome metrics and record."""
