// Parses JSON with a limit on nesting, through nlohmann's parser callback (which sees every
// container as it is read).
#include "kernels/strict_json.h"

#include "engine/errors.h"

namespace riskstar {

nlohmann::json parse_strict_json(std::string_view text, const std::string& what, const std::string& fix) {
  int depth = 0;  // lists and objects open
  using Event = nlohmann::json::parse_event_t;
  const nlohmann::json::parser_callback_t check = [&](int, Event event, nlohmann::json&) {
    switch (event) {
      case Event::object_start:
      case Event::array_start:
        if (depth >= kMaxJsonDepth)
          throw InputError(what + " nests lists or objects more than " + std::to_string(kMaxJsonDepth) +
                           " levels deep" + fix);
        ++depth;
        break;
      case Event::object_end:
      case Event::array_end:
        --depth;
        break;
      case Event::key:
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
