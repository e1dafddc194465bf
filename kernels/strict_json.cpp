// Parses JSON with a limit on nesting and a check for keys given twice: nlohmann's DOM builder
// behind a SAX handler that checks each event first (nlohmann's parser is iterative, so any depth
// is safe to scan). Not its parser callback: that DOM builder rescans the enclosing object at the
// end of each member object, which made a header of a million tensors take minutes.
#include "kernels/strict_json.h"

#include <set>
#include <vector>

#include "engine/errors.h"

namespace riskstar {

namespace {

using Json = nlohmann::json;

class StrictParser final : public nlohmann::json_sax<Json> {
 public:
  StrictParser(Json& result, const std::string& what, const std::string& fix)
      : build_(result), what_(what), fix_(fix) {}

  bool null() override { return build_.null(); }
  bool boolean(bool value) override { return build_.boolean(value); }
  bool number_integer(number_integer_t value) override { return build_.number_integer(value); }
  bool number_unsigned(number_unsigned_t value) override { return build_.number_unsigned(value); }
  bool number_float(number_float_t value, const string_t& text) override {
    return build_.number_float(value, text);
  }
  bool string(string_t& value) override { return build_.string(value); }
  bool binary(binary_t& value) override { return build_.binary(value); }
  bool start_object(std::size_t size) override { return open(true) && build_.start_object(size); }
  bool start_array(std::size_t size) override { return open(false) && build_.start_array(size); }
  bool end_object() override { return close() && build_.end_object(); }
  bool end_array() override { return close() && build_.end_array(); }
  bool key(string_t& key) override {
    Level& level = levels_.back();
    if (!level.keys.insert(key).second)
      throw InputError(what_ + " names \"" + key + "\" twice in " + place() +
                       " (JSON readers differ on which one counts)" + fix_);
    level.key = key;
    return build_.key(key);
  }
  bool parse_error(std::size_t, const std::string&, const nlohmann::detail::exception& error) override {
    throw InputError(what_ + " is not valid JSON (" + error.what() + ")" + fix_);
  }

 private:
  struct Level {
    std::set<std::string> keys;  // an object's keys so far (empty for a list)
    std::string key;             // an object's key whose value is being read
    bool object = false;
  };

  bool open(bool object) {
    if (levels_.size() >= std::size_t(kMaxJsonDepth))
      throw InputError(what_ + " nests lists or objects more than " + std::to_string(kMaxJsonDepth) +
                       " levels deep" + fix_);
    levels_.push_back({{}, {}, object});
    return true;
  }
  bool close() {
    levels_.pop_back();
    return true;
  }
  // Where a repeated key is: the keys leading to its object ("blocks.0.ln1.bias" > ...).
  std::string place() const {
    std::string path;
    for (std::size_t i = 0; i + 1 < levels_.size(); ++i) {
      if (!levels_[i].object) continue;
      path += (path.empty() ? "\"" : " > \"") + levels_[i].key + "\"";
    }
    return path.empty() ? std::string("the top-level object") : "the object at " + path;
  }

  nlohmann::detail::json_sax_dom_parser<Json> build_;  // nlohmann's own DOM builder (parse's)
  const std::string& what_;
  const std::string& fix_;
  std::vector<Level> levels_;  // the open lists and objects, outermost first
};

}  // namespace

nlohmann::json parse_strict_json(std::string_view text, const std::string& what, const std::string& fix) {
  Json result;
  StrictParser parser(result, what, fix);
  Json::sax_parse(text.begin(), text.end(), &parser);  // errors come through parse_error
  return result;
}

}  // namespace riskstar
