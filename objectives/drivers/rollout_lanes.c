/* A template for objectives.loop.fill_template (placeholders in braces): {lanes} runs of
   one loop advanced in lockstep, each sample as rollout_exact.c does for one run. The zoh
   of all lanes is one call of the kernel {kernel} (objectives.kernels, lane-minor data:
   element i of lane l at i * L + l; the inputs shared); a lane whose gear ends the sample
   in another segment is redone alone by the RK4 {step}, so every lane's numbers are the
   one-run driver's bit for bit. No plant equations here.
   params: lane l's loop parameters at params + l * {nparams}; tables: its discretization at
   tables + l * {ntable}; states: the lanes' loop states, lane-minor, updated in place so
   that the runs go on in chunks (the gear segments follow from the states); z, u: lane l's
   n outputs at z + l * stride; n_fallback[l]: lane l's RK4 samples in this call. */
static int {name}_block(double* B, const double* table, double segment, long l) {
  if (!(segment >= 0 && segment < {nsegments})) return 2;
  const double* from = table + {blocksize} * (long)segment;
  for (int i = 0; i < {blocksize}; ++i) B[i * {lanes} + l] = from[i];
  return 0;
}

int {name}_rollout(const double* params, const double* tables, const double* inputs, long n,
                   double* states, double* z, double* u, long stride, long* n_fallback) {
  enum { L = {lanes} };
  const double** arg; double** res; casadi_int* iw; double* w;
  double S[2][{nstate} * L], P[{nparams} * L], B[{blocksize} * L], O[3 * L];
  double one[{nstate}], next[{nstate}], out[2], segments[L];
  double *state = S[0], *after = S[1];
  int status = {name}_alloc(&arg, &res, &iw, &w);
  if (status) return status;
  memcpy(state, states, sizeof S[0]);
  for (long l = 0; l < L && !status; ++l) {
    n_fallback[l] = 0;
    for (int i = 0; i < {nparams}; ++i) P[i * L + l] = params[l * {nparams} + i];
    for (int i = 0; i < {nstate}; ++i) one[i] = state[i * L + l];
    arg[0] = one; arg[1] = params + l * {nparams}; res[0] = segments + l;
    status = {segment}(arg, res, iw, w, 0);
    if (!status) status = {name}_block(B, tables + l * {ntable}, segments[l], l);
  }
  for (long k = 0; k < n && !status; ++k) {
    const double* in = inputs + {ninputs} * k;
    {kernel}(state, in, P, B, after, O);
    for (long l = 0; l < L && !status; ++l) {
      if (O[2 * L + l] != segments[l]) {  /* a kink was crossed: RK4, this lane alone */
        ++n_fallback[l];
        for (int i = 0; i < {nstate}; ++i) one[i] = state[i * L + l];
        arg[0] = one; arg[1] = in; arg[2] = params + l * {nparams}; res[0] = next; res[1] = out;
        if ({step}(arg, res, iw, w, 0)) { status = 1; break; }
        for (int i = 0; i < {nstate}; ++i) after[i * L + l] = next[i];
        O[l] = out[0]; O[L + l] = out[1];
        arg[0] = next; arg[1] = params + l * {nparams}; res[0] = segments + l;
        if ({segment}(arg, res, iw, w, 0)) { status = 1; break; }
        status = {name}_block(B, tables + l * {ntable}, segments[l], l);
      }
      z[l * stride + k] = O[l]; u[l * stride + k] = O[L + l];
    }
    double* t = state; state = after; after = t;
  }
  memcpy(states, state, sizeof S[0]);
  free(arg); free(res); free(iw); free(w);
  return status;
}
