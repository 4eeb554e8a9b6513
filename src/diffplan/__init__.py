"""diffplan: LLM-enhanced differentiable trajectory planning for autonomous driving."""

__version__ = "0.1.0"
