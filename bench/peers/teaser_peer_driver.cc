// Timing driver for the original TEASER++ (peer for batloc's bench/bench_teaser.py).
//
// usage: teaser_peer_driver INPUT.txt [--mode exact|heuristic] [--reps R] [--warmup W]
//
// INPUT.txt: first line "N noise_bound", then N lines "sx sy sz dx dy dz" (correspondence i is
// (src_i, dst_i), model dst = R src + t). bench_teaser.py writes it from a teaser_reference npz.
// Parameters as in teaser_reference/results: cbar2 1, estimate_scaling false, GNC_TLS (factor
// 1.4, 100 iterations, cost threshold 1e-6), CHAIN TIM graph, PMC_EXACT or PMC_HEU, kcore
// threshold 0.5, max clique time limit 3600 s, max_clique_num_threads = omp_get_max_threads()
// (set OMP_NUM_THREADS for 1 thread). Each repetition builds a fresh solver (reusing one is
// unsafe upstream); only solve() is timed (steady_clock), after W untimed warm-up solves.
// Prints one JSON object on stdout.
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <iostream>
#include <string>
#include <vector>

#include <Eigen/Core>
#include <omp.h>

#include "teaser/registration.h"

static teaser::RobustRegistrationSolver::Params make_params(double nb, bool exact) {
  teaser::RobustRegistrationSolver::Params p;
  p.noise_bound = nb;
  p.cbar2 = 1.0;
  p.estimate_scaling = false;
  p.rotation_estimation_algorithm =
      teaser::RobustRegistrationSolver::ROTATION_ESTIMATION_ALGORITHM::GNC_TLS;
  p.rotation_gnc_factor = 1.4;
  p.rotation_max_iterations = 100;
  p.rotation_cost_threshold = 1e-6;
  p.rotation_tim_graph = teaser::RobustRegistrationSolver::INLIER_GRAPH_FORMULATION::CHAIN;
  p.inlier_selection_mode = exact ? teaser::RobustRegistrationSolver::INLIER_SELECTION_MODE::PMC_EXACT
                                  : teaser::RobustRegistrationSolver::INLIER_SELECTION_MODE::PMC_HEU;
  p.kcore_heuristic_threshold = 0.5;
  p.use_max_clique = true;
  p.max_clique_exact_solution = true;
  p.max_clique_time_limit = 3600;
  p.max_clique_num_threads = omp_get_max_threads();
  return p;
}

int main(int argc, char** argv) {
  if (argc < 2) {
    std::fprintf(stderr, "usage: %s INPUT.txt [--mode exact|heuristic] [--reps R] [--warmup W]\n",
                 argv[0]);
    return 2;
  }
  std::string path = argv[1], mode = "exact";
  int reps = 5, warmup = 1;
  for (int i = 2; i < argc; ++i) {
    std::string a = argv[i];
    if (a == "--mode" && i + 1 < argc) mode = argv[++i];
    else if (a == "--reps" && i + 1 < argc) reps = std::atoi(argv[++i]);
    else if (a == "--warmup" && i + 1 < argc) warmup = std::atoi(argv[++i]);
    else { std::fprintf(stderr, "unknown argument %s\n", a.c_str()); return 2; }
  }
  if ((mode != "exact" && mode != "heuristic") || reps < 1 || warmup < 0) {
    std::fprintf(stderr, "bad --mode/--reps/--warmup\n");
    return 2;
  }
  std::ifstream in(path);
  long n = 0;
  double nb = 0;
  if (!(in >> n >> nb) || n < 1) { std::fprintf(stderr, "cannot read header of %s\n", path.c_str()); return 2; }
  Eigen::Matrix<double, 3, Eigen::Dynamic> src(3, n), dst(3, n);
  for (long i = 0; i < n; ++i)
    if (!(in >> src(0, i) >> src(1, i) >> src(2, i) >> dst(0, i) >> dst(1, i) >> dst(2, i))) {
      std::fprintf(stderr, "short file %s at row %ld\n", path.c_str(), i);
      return 2;
    }
  const bool exact = mode == "exact";
  std::vector<double> times;
  teaser::RegistrationSolution sol;
  size_t clique = 0, rot_inl = 0;
  for (int k = 0; k < warmup + reps; ++k) {
    teaser::RobustRegistrationSolver solver(make_params(nb, exact));  // fresh solver each time
    auto t0 = std::chrono::steady_clock::now();
    sol = solver.solve(src, dst);
    auto t1 = std::chrono::steady_clock::now();
    if (k >= warmup) times.push_back(std::chrono::duration<double>(t1 - t0).count());
    clique = solver.getInlierMaxClique().size();
    rot_inl = solver.getRotationInliers().size();
  }
  std::vector<double> s = times;
  std::sort(s.begin(), s.end());
  double med = s.size() % 2 ? s[s.size() / 2] : 0.5 * (s[s.size() / 2 - 1] + s[s.size() / 2]);
  std::printf("{\"N\": %ld, \"noise_bound\": %.17g, \"mode\": \"%s\", \"omp_max_threads\": %d, "
              "\"reps\": %d, \"warmup\": %d, \"time_s\": %.9g, \"times_s\": [",
              n, nb, exact ? "PMC_EXACT" : "PMC_HEU", omp_get_max_threads(), reps, warmup, med);
  for (size_t i = 0; i < times.size(); ++i) std::printf("%s%.9g", i ? ", " : "", times[i]);
  std::printf("], \"valid\": %s, \"R\": [", sol.valid ? "true" : "false");
  for (int r = 0; r < 3; ++r)
    std::printf("%s[%.17g, %.17g, %.17g]", r ? ", " : "", sol.rotation(r, 0), sol.rotation(r, 1),
                sol.rotation(r, 2));
  std::printf("], \"t\": [%.17g, %.17g, %.17g], \"scale\": %.17g, \"max_clique_size\": %zu, "
              "\"n_rotation_inliers\": %zu}\n",
              sol.translation(0), sol.translation(1), sol.translation(2), sol.scale, clique, rot_inl);
  return 0;
}
