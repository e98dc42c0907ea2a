/* A template for objectives.loop.fill_template, its placeholders in braces: step, the
   RK4 loop step; nstate, its state size; ninputs, its input size. */
/* Rollout over n samples: inputs is n x {ninputs} (w, v, the noises), row-major. */
int {step}_rollout(const double* params, const double* table, const double* inputs, long n,
                   double* z, double* u, long* n_fallback) {
  const double** arg; double** res; casadi_int* iw; double* w;
  double state[{nstate}], next[{nstate}], out[2];
  int status = {step}_alloc(&arg, &res, &iw, &w);
  (void)table;
  memset(state, 0, sizeof state);
  for (long k = 0; k < n && !status; ++k) {
    arg[0] = state; arg[1] = inputs + {ninputs} * k; arg[2] = params;
    res[0] = next; res[1] = out;
    if ({step}(arg, res, iw, w, 0)) { status = 1; break; }
    memcpy(state, next, sizeof state);
    z[k] = out[0]; u[k] = out[1];
  }
  *n_fallback = 0;
  free(arg); free(res); free(iw); free(w);
  return status;
}
