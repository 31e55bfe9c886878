"""The controller side: the MIMO first-order SMC design (pure) and its daemon."""
