/* A template for objectives.loop.fill_template, its placeholders in braces: name, the
   library; step, the smooth loop step; adjoint, its reverse; ns, the state size; ni, the
   step's input size (w, v, one noise per sensor: the stride of inputs); nr, the
   realization size; zbound, the divergence bound on |z|. */
#include <math.h>
/* Status: 0 ok, 1 a CasADi function failed, 3 diverged (|z| >= bound or not finite),
   4 out of memory. */
static int {name}_run(const double* params, const double* width, const double* inputs, long n,
                      double* z, double* u, double* states, long* done,
                      const double** arg, double** res, casadi_int* iw, double* w) {
  double state[{ns}], next[{ns}], out[2];
  memset(state, 0, sizeof state);
  if (states) memcpy(states, state, sizeof state);
  *done = 0;
  for (long k = 0; k < n; ++k) {
    arg[0] = state; arg[1] = inputs + {ni} * k; arg[2] = params; arg[3] = width;
    res[0] = next; res[1] = out;
    if ({step}(arg, res, iw, w, 0)) return 1;
    if (!(fabs(out[0]) < {zbound}) || !isfinite(out[1])) return 3;
    for (int i = 0; i < {ns}; ++i) if (!isfinite(next[i])) return 3;
    memcpy(state, next, sizeof state);
    if (states) memcpy(states + {ns} * (k + 1), state, sizeof state);
    z[k] = out[0]; u[k] = out[1];
    *done = k + 1;
  }
  return 0;
}

int {name}_forward(const double* params, const double* width, const double* inputs, long n,
                   double* z, double* u, double* states, long* done) {
  const double** arg; double** res; casadi_int* iw; double* w;
  int status = {name}_alloc(&arg, &res, &iw, &w);
  if (!status) status = {name}_run(params, width, inputs, n, z, u, states, done, arg, res, iw, w);
  else status = 4;
  free(arg); free(res); free(iw); free(w);
  return status;
}

/* The reverse sweep over the states ((n + 1) x {ns}) of a forward rollout, with
   output seeds (gz[k], gu[k]) = dJ/d(z_k, u_k); grad = dJ/d(realization). */
int {name}_adjoint(const double* params, const double* width, const double* inputs, long n,
                   const double* states, const double* gz, const double* gu, double* grad) {
  const double** arg; double** res; casadi_int* iw; double* w;
  double lam[{ns}], lam_next[{ns}], seed[2], g[{nr}];
  int status = {name}_alloc(&arg, &res, &iw, &w);
  if (status) status = 4;
  for (int i = 0; i < {nr}; ++i) grad[i] = 0;
  memset(lam_next, 0, sizeof lam_next);
  for (long k = n - 1; k >= 0 && !status; --k) {
    seed[0] = gz[k]; seed[1] = gu[k];
    arg[0] = states + {ns} * k; arg[1] = inputs + {ni} * k; arg[2] = params; arg[3] = width;
    arg[4] = lam_next; arg[5] = seed;
    res[0] = lam; res[1] = g;
    if ({adjoint}(arg, res, iw, w, 0)) { status = 1; break; }
    memcpy(lam_next, lam, sizeof lam);
    for (int i = 0; i < {nr}; ++i) grad[i] += g[i];
  }
  free(arg); free(res); free(iw); free(w);
  return status;
}
