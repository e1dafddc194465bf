// A monotone priority queue on 64-bit keys (a radix heap), for Dijkstra-like passes.
#pragma once

#include <array>
#include <bit>
#include <cassert>
#include <cstdint>
#include <utility>
#include <vector>

namespace riskstar {

// pop() returns an entry of the smallest key, and every key pushed must be at least the last key
// popped, as Dijkstra's distances are. Bucket 0 holds the keys equal to the last popped one,
// bucket b > 0 those whose highest bit that differs from it is bit b - 1. A push is a few
// instructions (no sift), and an entry only ever moves to a lower bucket, at most 64 times in all:
// a binary heap's sift costs a dependent compare per level instead. clear() keeps the capacity,
// so a heap kept across queries stops allocating.
template <typename Value>
class RadixHeap {
 public:
  using Entry = std::pair<std::uint64_t, Value>;

  void clear() {
    for (auto& bucket : buckets_) bucket.clear();
    last_ = 0;
    size_ = 0;
  }
  bool empty() const { return size_ == 0; }
  std::size_t size() const { return size_; }

  void push(std::uint64_t key, Value value) {
    assert(key >= last_ && "a radix heap takes no key below the last one popped");
    buckets_[bucket_of(key)].push_back({key, value});
    ++size_;
  }

  // Removes and returns an entry of the smallest key (among equal keys, any); not on an empty heap.
  Entry pop() {
    assert(size_ > 0);
    if (buckets_[0].empty()) refill();
    const Entry entry = buckets_[0].back();
    buckets_[0].pop_back();
    --size_;
    return entry;
  }

 private:
  int bucket_of(std::uint64_t key) const {
    return key == last_ ? 0 : 64 - std::countl_zero(key ^ last_);
  }

  // The lowest non-empty bucket's smallest key becomes the last popped key, and the bucket's
  // entries are redistributed by it: they all land below it, the smallest in bucket 0.
  void refill() {
    int index = 1;
    while (buckets_[index].empty()) ++index;
    std::vector<Entry>& from = buckets_[index];
    std::uint64_t smallest = from.front().first;
    for (const Entry& entry : from) smallest = entry.first < smallest ? entry.first : smallest;
    last_ = smallest;
    for (const Entry& entry : from) buckets_[bucket_of(entry.first)].push_back(entry);
    from.clear();
  }

  std::array<std::vector<Entry>, 65> buckets_;
  std::uint64_t last_ = 0;
  std::size_t size_ = 0;
};

}  // namespace riskstar
