/* A template for objectives.loop.fill_template, its placeholders in braces: step, the
   RK4 loop step; nstate, its state size; ninputs, its input size. */
/* Advances n samples from the loop state in `state` (updated in place); inputs is
   n x {ninputs} (w, v, the noises), row-major. */
int {step}_rollout(const double* params, const double* table, const double* inputs, long n,
                   double* state, double* z, double* u, long* n_fallback) {
  const double** arg; double** res; casadi_int* iw; double* w;
  double next[{nstate}], out[2];
  int status = {step}_alloc(&arg, &res, &iw, &w);
  (void)table;
  for (long k = 0; k < n && !status; ++k) {
    arg[0] = state; arg[1] = inputs + {ninputs} * k; arg[2] = params;
    res[0] = next; res[1] = out;
    if ({step}(arg, res, iw, w, 0)) { status = 1; break; }
    memcpy(state, next, sizeof next);
    z[k] = out[0]; u[k] = out[1];
  }
  *n_fallback = 0;
  free(arg); free(res); free(iw); free(w);
  return status;
}
