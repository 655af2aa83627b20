# The sources every PIL image links besides its own main and the code under test (one list: the
# Makefile's image and twmr.target.pil's estimator image read it; bench/bench_estimator_pil.py's f32q
# image through twmr.target.pil.arm_build).
PIL_RUNTIME_SRCS := pil_runtime.c semihost.c
