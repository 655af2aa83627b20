"""The controller's design: LQR, pole placement, OISMC and SMC, the design file, the discrete law, the estimator."""
