// JSON read from a file the user gave (a safetensors header, a model config): nlohmann's parser
// with a limit on nesting.
#pragma once

#include <string>
#include <string_view>

#include <nlohmann/json.hpp>

namespace riskstar {

// Deepest nesting of lists and objects accepted. A safetensors header nests 3 levels and a model
// config 1; nlohmann parses any depth, but dump() (which messages use) recurses and overflowed the
// stack on a shape of 100,000 nested lists.
inline constexpr int kMaxJsonDepth = 64;

// Parses `text`. Throws InputError "<what> is not valid JSON (...)<fix>" or "<what> nests lists or
// objects more than 64 levels deep<fix>".
nlohmann::json parse_strict_json(std::string_view text, const std::string& what, const std::string& fix);

}  // namespace riskstar
