"""Participant pages: Jinja2 templates and static JS/CSS from web/, served under /study/<slug> and /static."""
