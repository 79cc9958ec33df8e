// ParallelFor over XLA's intra-op thread pool, shared by the jax_acc CPU kernels.
#ifndef JAX_ACC_PARALLEL_FOR_H_
#define JAX_ACC_PARALLEL_FOR_H_

#include <algorithm>
#include <atomic>
#include <condition_variable>
#include <cstdint>
#include <memory>
#include <mutex>

#include "xla/ffi/api/ffi.h"

namespace jax_acc {

// Runs body(begin, end) over [0, count) in chunks, on this thread and on XLA's intra-op pool.
// Chunks are claimed from a shared counter, so this thread never waits for a task that has not
// started: a task the pool starts late (its threads busy, e.g. with another call of this kernel
// waiting the same way) finds nothing left and returns. This thread waits only for chunks
// that other threads have claimed and are running, which cannot deadlock.
template <typename Body>
void ParallelFor(xla::ffi::ThreadPool& pool, int64_t count, const Body& body) {
  const int64_t threads = std::max<int64_t>(1, pool.num_threads() + 1);
  const int64_t chunks = std::min<int64_t>(count, 4 * threads);
  if (chunks <= 1 || threads <= 1) {
    body(0, count);
    return;
  }
  struct Shared {
    std::atomic<int64_t> next{0}, remaining{0};
    std::mutex mutex;
    std::condition_variable done;
  };
  auto shared = std::make_shared<Shared>();
  shared->remaining = chunks;
  const int64_t per = (count + chunks - 1) / chunks;
  // Late tasks only touch `shared` (kept alive by their copy) and never call `body`.
  auto work = [shared, chunks, per, count, &body] {
    for (int64_t c; (c = shared->next.fetch_add(1)) < chunks;) {
      body(std::min(count, c * per), std::min(count, (c + 1) * per));
      if (shared->remaining.fetch_sub(1) == 1) {
        std::lock_guard<std::mutex> lock(shared->mutex);
        shared->done.notify_all();
      }
    }
  };
  for (int64_t t = 1; t < std::min(threads, chunks); ++t) pool.Schedule([work] { work(); });
  work();
  std::unique_lock<std::mutex> lock(shared->mutex);
  shared->done.wait(lock, [&] { return shared->remaining.load() == 0; });
}

}  // namespace jax_acc

#endif  // JAX_ACC_PARALLEL_FOR_H_
