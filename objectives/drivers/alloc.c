/* A template for objectives.loop.fill_template, its placeholders in braces: prefix, the
   library's name; works, its CasADi functions' work-size queries. Allocates the largest
   work vectors they need. */
static int {prefix}_alloc(const double*** arg, double*** res, casadi_int** iw, double** w) {
  casadi_int sz_arg = 4, sz_res = 2, sz_iw = 1, sz_w = 1, a, r, i, x;
  int (*work[])(casadi_int*, casadi_int*, casadi_int*, casadi_int*) = {{works}};
  for (unsigned j = 0; j < sizeof work / sizeof work[0]; ++j) {
    work[j](&a, &r, &i, &x);
    if (a > sz_arg) sz_arg = a;
    if (r > sz_res) sz_res = r;
    if (i > sz_iw) sz_iw = i;
    if (x > sz_w) sz_w = x;
  }
  *arg = malloc(sizeof(double*) * sz_arg);
  *res = malloc(sizeof(double*) * sz_res);
  *iw = malloc(sizeof(casadi_int) * sz_iw);
  *w = malloc(sizeof(double) * sz_w);
  return !(*arg && *res && *iw && *w);
}
