"""The policy service (`cw-marl serve`): sessions, micro-batching, the FastAPI app."""
