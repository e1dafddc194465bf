// JSON read from a file the user gave (a safetensors header, a model config): nlohmann's parser
// plus the two things it lets through that a loader must refuse.
#pragma once

#include <string>
#include <string_view>

#include <nlohmann/json.hpp>

namespace riskstar {

// Deepest nesting of lists and objects accepted. A safetensors header nests 3 levels and a model
// config 1; nlohmann parses any depth, but dump() (which messages use) recurses and overflowed the
// stack on a shape of 100,000 nested lists.
inline constexpr int kMaxJsonDepth = 64;

// Parses `text`. Throws InputError "<what> is not valid JSON (...)<fix>", "<what> nests lists or
// objects more than 64 levels deep<fix>" or, for a key given twice in one object (which of the two
// counts differs from reader to reader: nlohmann and Python keep the last, the safetensors library
// refuses the file), "<what> names "KEY" twice in <the object>...<fix>".
nlohmann::json parse_strict_json(std::string_view text, const std::string& what, const std::string& fix);

}  // namespace riskstar
