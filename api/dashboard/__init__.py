"""The web dashboard at `/` (routes.py); api.app includes its router when present."""
