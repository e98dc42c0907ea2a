/* A template for objectives.loop.fill_template (placeholders in braces). Follows
   exact_step_function: zoh with the start segment's block; if the end segment differs,
   redo the sample with the RK4 step. No plant equations here; nstate and ninputs are
   the step's sizes; zoh_call, the call of the zoh sample (CasADi's function, or its
   re-addressed kernel from objectives.kernels, arguments state, the sample's inputs,
   params, the segment's block, then next and out). Advances n samples from the loop state in `state` (updated in place,
   so that a run can go on in chunks: the gear segment follows from the state). */
int {exact}_rollout(const double* params, const double* table, const double* inputs, long n,
                    double* state, double* z, double* u, long* n_fallback) {
  const double** arg; double** res; casadi_int* iw; double* w;
  double next[{nstate}], out[3], segment = 0;
  long fallbacks = 0;
  int status = {exact}_alloc(&arg, &res, &iw, &w);
  if (!status) {
    arg[0] = state; arg[1] = params; res[0] = &segment;
    status = {segment}(arg, res, iw, w, 0);
  }
  for (long k = 0; k < n && !status; ++k) {
    if (!(segment >= 0 && segment < {nsegments})) { status = 2; break; }
    arg[0] = state; arg[1] = inputs + {ninputs} * k; arg[2] = params;
    arg[3] = table + {blocksize} * (long)segment;
    res[0] = next; res[1] = out;
    {zoh_call}
    if (out[2] == segment) {
      memcpy(state, next, sizeof next);
    } else {  /* a kink was crossed: redo the sample by RK4 */
      ++fallbacks;
      arg[0] = state; arg[1] = inputs + {ninputs} * k; arg[2] = params;
      res[0] = next; res[1] = out;
      if ({step}(arg, res, iw, w, 0)) { status = 1; break; }
      memcpy(state, next, sizeof next);
      arg[0] = state; arg[1] = params; res[0] = &segment;
      if ({segment}(arg, res, iw, w, 0)) { status = 1; break; }
    }
    z[k] = out[0]; u[k] = out[1];
  }
  *n_fallback = fallbacks;
  free(arg); free(res); free(iw); free(w);
  return status;
}
