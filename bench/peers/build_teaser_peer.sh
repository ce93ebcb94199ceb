#!/bin/sh
# Rebuilds the TEASER++ peer for bench/bench_teaser.py (run after the search tool's fetch of
# github:MIT-SPARK/TEASER-plusplus, github:jingnanshi/pmc, github:jingnanshi/spectra,
# github:ddiakopoulos/tinyply; no network needed), in /tmp/peers/teaser, outside the repository;
# the timing driver is bench/peers/teaser_peer_driver.cc (ours). Run: sh bench/peers/build_teaser_peer.sh
set -e
P=/tmp/peers/teaser; M=/work/.mirror
mkdir -p $P/src $P/deps/pmc $P/deps/spectra $P/deps/tinyply $P/deps/eigen
# only the paths the build needs (the mirror lacks some large example blobs)
git --git-dir=$M/MIT-SPARK+TEASER-plusplus/repo archive f91cfdb CMakeLists.txt cmake teaser LICENSE doc | tar -x -C $P/src
git --git-dir=$M/jingnanshi+pmc/repo archive a2dfd612a501bca83c47206255dbbff619481f97 | tar -x -C $P/deps/pmc
git --git-dir=$M/jingnanshi+spectra/repo archive 5c4fb1de050847988faaaaa50f60e7d3d5f16143 | tar -x -C $P/deps/spectra
git --git-dir=$M/ddiakopoulos+tinyply/repo archive 69a729f57cc782d45719311bada15b7b5d5cb466 | tar -x -C $P/deps/tinyply
dpkg -x /var/cache/apt/archives/libeigen3-dev_3.4.0-4_all.deb $P/deps/eigen
# the one-line params fix (teaser_reference's "patched" runs): reset(const Params&) stores params_
grep -q 'params_ = params;' $P/src/teaser/include/teaser/registration.h || \
  sed -i 's|^  void reset(const Params& params) {$|&\n    params_ = params;  // peer build: the one-line fix of teaser_reference patched_*|' \
    $P/src/teaser/include/teaser/registration.h
cmake -S $P/src -B $P/build -DCMAKE_BUILD_TYPE=Release -DBUILD_TESTS=OFF -DBUILD_PYTHON_BINDINGS=OFF \
  -DBUILD_DOC=OFF -DBUILD_SHARED_LIBS=OFF -DENABLE_DIAGNOSTIC_PRINT=OFF \
  -DEigen3_DIR=$P/deps/eigen/usr/share/eigen3/cmake -DFETCHCONTENT_FULLY_DISCONNECTED=ON \
  -DFETCHCONTENT_SOURCE_DIR_PMC=$P/deps/pmc -DFETCHCONTENT_SOURCE_DIR_SPECTRA=$P/deps/spectra \
  -DFETCHCONTENT_SOURCE_DIR_TINYPLY=$P/deps/tinyply
make -C $P/build -j2 teaser_registration
HERE=$(cd "$(dirname "$0")" && pwd)
mkdir -p $P/driver
g++ -std=c++14 -O3 -DNDEBUG -fopenmp -I$P/src/teaser/include -I$P/deps/pmc/include \
  -I$P/deps/eigen/usr/include/eigen3 $HERE/teaser_peer_driver.cc -o $P/driver/teaser_peer_driver \
  $P/build/teaser/libteaser_registration.a $P/build/_deps/pmc-build/libpmc.a
echo "built $P/driver/teaser_peer_driver"
