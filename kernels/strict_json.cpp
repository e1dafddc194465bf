// Parses JSON with a limit on nesting and a check for keys given twice, through nlohmann's
// parser callback (which sees every key and container as it is read).
#include "kernels/strict_json.h"

#include <set>
#include <vector>

#include "engine/errors.h"

namespace riskstar {

nlohmann::json parse_strict_json(std::string_view text, const std::string& what, const std::string& fix) {
  struct Level {
    bool object = false;
    std::set<std::string> keys;  // object: the keys so far
    std::string key;             // object: the key whose value is being read
  };
  std::vector<Level> levels;  // the open lists and objects, outermost first
  // Where a duplicate is: the keys leading to its object ("blocks.0.ln1.bias" > ...).
  const auto place = [&levels] {
    std::string path;
    for (std::size_t i = 0; i + 1 < levels.size(); ++i) {
      if (!levels[i].object) continue;
      path += (path.empty() ? "\"" : " > \"") + levels[i].key + "\"";
    }
    return path.empty() ? std::string("the top-level object") : "the object at " + path;
  };
  using Event = nlohmann::json::parse_event_t;
  const nlohmann::json::parser_callback_t check = [&](int, Event event, nlohmann::json& parsed) {
    switch (event) {
      case Event::object_start:
      case Event::array_start:
        if (levels.size() >= std::size_t(kMaxJsonDepth))
          throw InputError(what + " nests lists or objects more than " + std::to_string(kMaxJsonDepth) +
                           " levels deep" + fix);
        levels.push_back({event == Event::object_start, {}, {}});
        break;
      case Event::key: {
        Level& level = levels.back();
        std::string key = parsed.get<std::string>();
        if (!level.keys.insert(key).second)
          throw InputError(what + " names \"" + key + "\" twice in " + place() +
                           " (JSON readers differ on which one counts)" + fix);
        level.key = std::move(key);
        break;
      }
      case Event::object_end:
      case Event::array_end:
        levels.pop_back();
        break;
      case Event::value:
        break;
    }
    return true;
  };
  try {
    return nlohmann::json::parse(text.begin(), text.end(), check);
  } catch (const nlohmann::json::exception& error) {  // parse_error, or out_of_range for a number overflow
    throw InputError(what + " is not valid JSON (" + error.what() + ")" + fix);
  }
}

}  // namespace riskstar
