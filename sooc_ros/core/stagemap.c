/* A compiled kernel of one interval evaluated over N intervals, with N a run-time number.

   sooc_map calls a CasADi-generated function f (its C API: arg, res, iw, w, mem) once per stage
   k = 0..N-1, or N-1..0 when reverse: input i at in_base[i] + k * in_stride[i] (stride 0: the same
   array for every stage; NULL: zeros), output o at out_base[o] + k * out_stride[o] (NULL: not
   computed). Returns 0, or 1 + a stage whose evaluation failed.

   With nthreads <= 1 (or reverse) the stages run in order on the calling thread, so a stage may
   read what the one before it wrote (a Riccati recursion, a rollout). Otherwise up to nthreads - 1
   pool threads help: every thread, the caller included, claims the next unclaimed stage from one
   atomic ticket (generation << 32 | next stage) until none is left, and the caller returns once
   every stage is done. The caller never waits for a helper to start, only for stages a helper has
   claimed: a helper that is asleep or descheduled (the other core busy with another process) takes
   nothing, and the caller does all the stages itself. Helpers spin for SPIN_NS after their last
   job (a sleeping thread took ~100 us to wake in these VMs, longer than a stage Hessian map), then
   sleep on a condition variable. Compiled once per machine (core.stagewise), not per model or N. */
#define _GNU_SOURCE
#include <pthread.h>
#include <sched.h>
#include <stdatomic.h>
#include <stdint.h>
#include <stdlib.h>
#include <time.h>

typedef long long cint; /* casadi_int */
typedef int (*sooc_fn)(const double **arg, double **res, cint *iw, double *w, int mem);

#define MAX_HELPERS 15
#define SPIN_NS 1000000LL /* helpers stay awake 1 ms after a job */

typedef struct {
  sooc_fn f;
  cint N;
  int n_arg, n_in, n_res, n_out;
  const double **in_base;
  const cint *in_stride;
  double **out_base;
  const cint *out_stride;
  cint sz_iw, sz_w;
  int helpers; /* how many helpers may take part */
} job_t;

static int stage(const job_t *j, cint k, cint *iw, double *w) {
  const double *arg[j->n_arg > 0 ? j->n_arg : 1];
  double *res[j->n_res > 0 ? j->n_res : 1];
  int i;
  for (i = 0; i < j->n_arg; ++i) arg[i] = 0;
  for (i = 0; i < j->n_res; ++i) res[i] = 0;
  for (i = 0; i < j->n_in; ++i) arg[i] = j->in_base[i] ? j->in_base[i] + k * j->in_stride[i] : 0;
  for (i = 0; i < j->n_out; ++i) res[i] = j->out_base[i] ? j->out_base[i] + k * j->out_stride[i] : 0;
  return j->f(arg, res, iw, w, 0);
}

/* ---- the pool */
static job_t job;                        /* valid while its generation's stages are claimable */
static _Atomic uint64_t ticket;          /* generation << 32 | next stage */
static _Atomic cint done;                /* stages finished in this generation */
static _Atomic int failed;               /* 1 + failed stage, 0 */
static _Atomic int sleepers;
static int n_helpers;
static pthread_mutex_t lock = PTHREAD_MUTEX_INITIALIZER;
static pthread_cond_t wake = PTHREAD_COND_INITIALIZER;
static pthread_mutex_t caller = PTHREAD_MUTEX_INITIALIZER; /* one parallel map at a time */

static long long now_ns(void) {
  struct timespec t;
  clock_gettime(CLOCK_MONOTONIC, &t);
  return (long long)t.tv_sec * 1000000000LL + t.tv_nsec;
}

/* claim and run stages of the current generation gen; returns when none is left */
static void work(uint64_t gen, cint **iw, cint *n_iw, double **w, cint *n_w) {
  for (;;) {
    uint64_t t = atomic_load_explicit(&ticket, memory_order_acquire);
    if ((t >> 32) != gen) return;
    cint k = (cint)(t & 0xffffffffu);
    if (k >= job.N) return;
    if (!atomic_compare_exchange_weak_explicit(&ticket, &t, t + 1, memory_order_acq_rel,
                                               memory_order_acquire))
      continue;
    /* stage k of gen is ours: job stays gen's until done reaches N */
    if (*n_iw < job.sz_iw) { free(*iw); *iw = malloc(sizeof(cint) * (size_t)job.sz_iw); *n_iw = *iw ? job.sz_iw : 0; }
    if (*n_w < job.sz_w) { free(*w); *w = malloc(sizeof(double) * (size_t)job.sz_w); *n_w = *w ? job.sz_w : 0; }
    int rc = (*n_iw < job.sz_iw || *n_w < job.sz_w) ? 1 : stage(&job, k, *iw, *w);
    if (rc) {
      int expect = 0;
      atomic_compare_exchange_strong(&failed, &expect, (int)(k + 1));
    }
    atomic_fetch_add_explicit(&done, 1, memory_order_acq_rel);
  }
}

static void *helper_main(void *arg) {
  int me = (int)(intptr_t)arg;
  cint *iw = 0, n_iw = 0;
  double *w = 0;
  cint n_w = 0;
  uint64_t seen = atomic_load(&ticket) >> 32;
  for (;;) {
    long long until = now_ns() + SPIN_NS;
    uint64_t gen;
    int spins = 0;
    while ((gen = atomic_load_explicit(&ticket, memory_order_acquire) >> 32) == seen) {
      if (++spins % 16 == 0) sched_yield(); /* a busy machine's other processes come first */
      if (spins % 64 == 0 && now_ns() > until) {
        pthread_mutex_lock(&lock);
        atomic_fetch_add(&sleepers, 1);
        while ((atomic_load(&ticket) >> 32) == seen) pthread_cond_wait(&wake, &lock);
        atomic_fetch_sub(&sleepers, 1);
        pthread_mutex_unlock(&lock);
      }
    }
    seen = gen;
    if (me < job.helpers) work(gen, &iw, &n_iw, &w, &n_w);
  }
  return 0;
}

static int ensure_helpers(int want) {
  if (want > MAX_HELPERS) want = MAX_HELPERS;
  while (n_helpers < want) {
    pthread_t t;
    pthread_attr_t a;
    pthread_attr_init(&a);
    pthread_attr_setdetachstate(&a, PTHREAD_CREATE_DETACHED);
    if (pthread_create(&t, &a, helper_main, (void *)(intptr_t)n_helpers) != 0) {
      pthread_attr_destroy(&a);
      break;
    }
    pthread_attr_destroy(&a);
    ++n_helpers;
  }
  return n_helpers;
}

int sooc_map(sooc_fn f, cint N, int reverse, int nthreads, int n_arg, int n_in,
             const double **in_base, const cint *in_stride, int n_res, int n_out,
             double **out_base, const cint *out_stride, cint *iw, cint sz_iw, double *w,
             cint sz_w) {
  cint kk;
  if (nthreads <= 1 || reverse || N < 2 || N > 0xffffffffLL) {
    job_t j = {f, N, n_arg, n_in, n_res, n_out, in_base, in_stride, out_base, out_stride,
               sz_iw, sz_w, 0};
    for (kk = 0; kk < N; ++kk) {
      cint k = reverse ? N - 1 - kk : kk;
      if (stage(&j, k, iw, w)) return (int)(k + 1);
    }
    return 0;
  }
  pthread_mutex_lock(&caller);
  int helpers = ensure_helpers(nthreads - 1);
  if (helpers > nthreads - 1) helpers = nthreads - 1;
  job_t j = {f, N, n_arg, n_in, n_res, n_out, in_base, in_stride, out_base, out_stride,
             sz_iw, sz_w, helpers};
  job = j;
  atomic_store(&done, 0);
  atomic_store(&failed, 0);
  uint64_t gen = (atomic_load(&ticket) >> 32) + 1;
  atomic_store_explicit(&ticket, gen << 32, memory_order_release); /* publishes job */
  if (atomic_load(&sleepers) > 0) {
    pthread_mutex_lock(&lock);
    pthread_cond_broadcast(&wake);
    pthread_mutex_unlock(&lock);
  }
  /* the caller's own share, with its own work arrays */
  for (;;) {
    uint64_t t = atomic_load_explicit(&ticket, memory_order_acquire);
    cint k = (cint)(t & 0xffffffffu);
    if (k >= N) break;
    if (!atomic_compare_exchange_weak_explicit(&ticket, &t, t + 1, memory_order_acq_rel,
                                               memory_order_acquire))
      continue;
    if (stage(&job, k, iw, w)) {
      int expect = 0;
      atomic_compare_exchange_strong(&failed, &expect, (int)(k + 1));
    }
    atomic_fetch_add_explicit(&done, 1, memory_order_acq_rel);
  }
  int waits = 0;
  while (atomic_load_explicit(&done, memory_order_acquire) < N) /* stages a helper is finishing */
    if (++waits % 1024 == 0) sched_yield();
  int rc = atomic_load(&failed);
  pthread_mutex_unlock(&caller);
  return rc;
}
