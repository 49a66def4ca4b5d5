"""lsdtorch: provably convergent motion policies learned from demonstrations.

Notation (used in code and docs alike)
--------------------------------------
x      state, relative to the goal (the goal is the origin), shape ``(..., n)``
ẋ      velocity, ``f(x)``
x*     the goal, in data coordinates (``policy.goal``)
V      the energy, ``V(x) = w_0 ||x||^2 + sum_i w_i phi_i(x)``  (paper eq. 10)
f      the controller, ``f(x) = sum_i W_i grad phi_i(x) + w_v grad V(x)``  (eq. 15)
phi    basis functions: a quadratic bowl and Gaussian radial basis functions
xi     demonstrations ``xi^{t,n}`` with velocities ``xi_dot^{t,n}``
eps    the grid spacing of the constraint search (Algorithms 2 and 3)
"""

__version__ = "0.1.0"
