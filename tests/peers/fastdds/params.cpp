// A ROS 2 tool's view of the sight node's parameters through eProsima Fast DDS (C++, Debian's
// libfastrtps-dev 2.9), the way rmw_fastrtps clients call a service: what `ros2 param
// list/get/set/describe` do under rmw_fastrtps.
//
//     sight_peer_fastdds_params DOMAIN NODE SET_STEPS
//
// rmw_fastrtps's mapping (rmw_fastrtps_shared_cpp rmw_request.cpp, rmw_response.cpp): the
// request is the bare message, written with a related sample identity whose writer GUID is the
// client's reply reader; the server answers with that GUID and the request's sequence number as
// the reply's related sample identity, and the client takes only replies naming its reader (or
// its writer). Types from tests/peers/idl/rcl_interfaces_srv.idl.
//
// On loopback only, it waits for the services, then lists the parameters, gets `steps`, sets
// `steps` to SET_STEPS and `sampler` to an invalid name, describes `samples`, gets `steps` and
// `sampler` again, gets some parameters' types, and sets `samples` and `steps` atomically, once
// with an out-of-range `steps` (nothing changes) and once valid (`samples` 2, `steps` 5), then
// back to `steps` SET_STEPS. It prints one JSON object of the replies; the test asserts on it.
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include <fastdds/dds/domain/DomainParticipant.hpp>
#include <fastdds/dds/domain/DomainParticipantFactory.hpp>
#include <fastdds/dds/publisher/DataWriter.hpp>
#include <fastdds/dds/publisher/Publisher.hpp>
#include <fastdds/dds/subscriber/DataReader.hpp>
#include <fastdds/dds/subscriber/SampleInfo.hpp>
#include <fastdds/dds/subscriber/Subscriber.hpp>
#include <fastdds/dds/topic/TypeSupport.hpp>
#include <fastdds/rtps/common/WriteParams.h>
#include <fastdds/rtps/transport/UDPv4TransportDescriptor.h>
#include <fastrtps/utils/IPLocator.h>

#include "rcl_interfaces_srvPubSubTypes.h"

using namespace eprosima::fastdds::dds;
using eprosima::fastrtps::rtps::IPLocator;
using eprosima::fastrtps::rtps::Locator_t;
using eprosima::fastrtps::rtps::WriteParams;
namespace msg = rcl_interfaces::msg::dds_;
namespace srv = rcl_interfaces::srv::dds_;

namespace {

constexpr double REPLY_S = 10.0;

double now_s() {
  return std::chrono::duration<double>(std::chrono::system_clock::now().time_since_epoch()).count();
}

[[noreturn]] void fail(const std::string& what) {
  std::fprintf(stderr, "%s\n", what.c_str());
  std::exit(1);
}

template <class T>
T* must(T* p, const std::string& what) {
  if (!p) fail("cannot create " + what);
  return p;
}

std::string str(const std::string& s) {
  std::ostringstream o;
  o << '"';
  for (unsigned char c : s) {
    if (c == '"' || c == '\\')
      o << '\\' << c;
    else if (c < 0x20) {
      char b[8];
      std::snprintf(b, sizeof b, "\\u%04x", c);
      o << b;
    } else
      o << c;
  }
  o << '"';
  return o.str();
}

std::string value(const msg::ParameterValue_& v) {
  std::ostringstream o;
  o.precision(17);
  o << "{\"type\":" << unsigned(v.type_()) << ",\"bool\":" << (v.bool_value_() ? "true" : "false")
    << ",\"integer\":" << v.integer_value_() << ",\"double\":" << v.double_value_()
    << ",\"string\":" << str(v.string_value_()) << "}";
  return o.str();
}

struct Matched {
  DataWriter* w;
  DataReader* r;
  bool ok() const {
    PublicationMatchedStatus p;
    SubscriptionMatchedStatus s;
    w->get_publication_matched_status(p);
    r->get_subscription_matched_status(s);
    return p.current_count > 0 && s.current_count > 0;
  }
};

// One service client, as rmw_fastrtps makes one: a request writer and a reply reader.
template <class Req, class Rep>
struct Client {
  DataWriter* w;
  DataReader* r;
  int foreign = 0;  // replies taken that named another client

  // Writes `req` with the reply reader's GUID as related sample identity (rmw_send_request) and
  // takes replies until one names this client and the request's sequence number.
  bool call(Req& req, Rep& rep) {
    WriteParams wp;
    wp.related_sample_identity().writer_guid() = r->guid();
    if (!w->write(&req, wp)) fail("cannot write a request");
    const auto sent = wp.sample_identity().sequence_number();
    const double t0 = now_s();
    while (now_s() - t0 < REPLY_S) {
      SampleInfo info;
      while (r->take_next_sample(&rep, &info) == ReturnCode_t::RETCODE_OK) {
        if (!info.valid_data) continue;
        const auto& rsi = info.related_sample_identity;
        if ((rsi.writer_guid() == r->guid() || rsi.writer_guid() == w->guid()) && rsi.sequence_number() == sent)
          return true;
        foreign++;
      }
      std::this_thread::sleep_for(std::chrono::milliseconds(10));
    }
    std::fprintf(stderr, "%s: no reply within %.0f s\n", w->get_topic()->get_name().c_str(), REPLY_S);
    return false;
  }
};

}  // namespace

int main(int argc, char** argv) {
  if (argc != 4) {
    std::fprintf(stderr, "usage: %s DOMAIN NODE SET_STEPS\n", argv[0]);
    return 2;
  }
  const int domain = std::atoi(argv[1]);
  const std::string node = argv[2];
  const long long set_steps = std::atoll(argv[3]);

  DomainParticipantQos pq;
  pq.name("sight_peer_fastdds_params");
  auto udp = std::make_shared<eprosima::fastdds::rtps::UDPv4TransportDescriptor>();
  udp->interfaceWhiteList.push_back("127.0.0.1");
  pq.transport().user_transports.push_back(udp);
  pq.transport().use_builtin_transports = false;
  Locator_t peer;
  peer.kind = LOCATOR_KIND_UDPv4;
  IPLocator::setIPv4(peer, 127, 0, 0, 1);
  pq.wire_protocol().builtin.initialPeersList.push_back(peer);
  auto* dp = must(DomainParticipantFactory::get_instance()->create_participant(domain, pq), "participant");
  auto* pub = must(dp->create_publisher(PUBLISHER_QOS_DEFAULT), "publisher");
  auto* sub = must(dp->create_subscriber(SUBSCRIBER_QOS_DEFAULT), "subscriber");

  // rmw_qos_profile_services_default: reliable, volatile, keep last 10.
  DataWriterQos wq = DATAWRITER_QOS_DEFAULT;
  wq.reliability().kind = RELIABLE_RELIABILITY_QOS;
  wq.durability().kind = VOLATILE_DURABILITY_QOS;
  wq.history().kind = KEEP_LAST_HISTORY_QOS;
  wq.history().depth = 10;
  DataReaderQos rq = DATAREADER_QOS_DEFAULT;
  rq.reliability().kind = RELIABLE_RELIABILITY_QOS;
  rq.durability().kind = VOLATILE_DURABILITY_QOS;
  rq.history().kind = KEEP_LAST_HISTORY_QOS;
  rq.history().depth = 10;

  std::vector<Matched> ends;
  auto client = [&](const std::string& name, TopicDataType* req_t, TopicDataType* rep_t) {
    TypeSupport tq(req_t), tr(rep_t);
    if (tq.register_type(dp) != ReturnCode_t::RETCODE_OK || tr.register_type(dp) != ReturnCode_t::RETCODE_OK)
      fail("cannot register the types of " + name);
    auto* q = must(dp->create_topic("rq/" + node + "/" + name + "Request", tq.get_type_name(), TOPIC_QOS_DEFAULT),
                   name + " request topic");
    auto* r = must(dp->create_topic("rr/" + node + "/" + name + "Reply", tr.get_type_name(), TOPIC_QOS_DEFAULT),
                   name + " reply topic");
    auto* w = must(pub->create_datawriter(q, wq), name + " request writer");
    auto* rd = must(sub->create_datareader(r, rq), name + " reply reader");
    ends.push_back({w, rd});
    return std::make_pair(w, rd);
  };
  auto [lw, lr] = client("list_parameters", new srv::ListParameters_Request_PubSubType(),
                         new srv::ListParameters_Response_PubSubType());
  auto [gw, gr] = client("get_parameters", new srv::GetParameters_Request_PubSubType(),
                         new srv::GetParameters_Response_PubSubType());
  auto [sw, sr] = client("set_parameters", new srv::SetParameters_Request_PubSubType(),
                         new srv::SetParameters_Response_PubSubType());
  auto [dw, dr] = client("describe_parameters", new srv::DescribeParameters_Request_PubSubType(),
                         new srv::DescribeParameters_Response_PubSubType());
  auto [tw, tr] = client("get_parameter_types", new srv::GetParameterTypes_Request_PubSubType(),
                         new srv::GetParameterTypes_Response_PubSubType());
  auto [aw, ar] = client("set_parameters_atomically", new srv::SetParametersAtomically_Request_PubSubType(),
                         new srv::SetParametersAtomically_Response_PubSubType());
  Client<srv::ListParameters_Request_, srv::ListParameters_Response_> list{lw, lr};
  Client<srv::GetParameters_Request_, srv::GetParameters_Response_> get{gw, gr};
  Client<srv::SetParameters_Request_, srv::SetParameters_Response_> set{sw, sr};
  Client<srv::DescribeParameters_Request_, srv::DescribeParameters_Response_> describe{dw, dr};
  Client<srv::GetParameterTypes_Request_, srv::GetParameterTypes_Response_> types{tw, tr};
  Client<srv::SetParametersAtomically_Request_, srv::SetParametersAtomically_Response_> atomic{aw, ar};

  // As rclpy's wait_for_service (rmw_service_server_is_available): both ends matched.
  const double t0 = now_s();
  for (;;) {
    bool ok = true;
    for (const auto& e : ends) ok = ok && e.ok();
    if (ok) break;
    if (now_s() - t0 > 60.0) fail("no match with the node's parameter services within 60 s");
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
  }

  std::ostringstream out;
  out << "{\"list\":";
  {
    srv::ListParameters_Request_ q;
    q.depth_(0);
    srv::ListParameters_Response_ r;
    if (list.call(q, r)) {
      out << "[";
      const auto& n = r.result_().names_();
      for (size_t i = 0; i < n.size(); i++) out << (i ? "," : "") << str(n[i]);
      out << "]";
    } else
      out << "null";
  }
  auto get_values = [&](const std::vector<std::string>& names) {
    srv::GetParameters_Request_ q;
    q.names_(names);
    srv::GetParameters_Response_ r;
    if (!get.call(q, r)) return std::string("null");
    std::string o = "{";
    for (size_t i = 0; i < r.values_().size() && i < names.size(); i++)
      o += (i ? "," : "") + str(names[i]) + ":" + value(r.values_()[i]);
    return o + "}";
  };
  out << ",\"get_before\":" << get_values({"steps"});
  out << ",\"set\":";
  {
    msg::Parameter_ steps, sampler;
    steps.name_("steps");
    steps.value_().type_(2);
    steps.value_().integer_value_(set_steps);
    sampler.name_("sampler");
    sampler.value_().type_(4);
    sampler.value_().string_value_("euler");
    srv::SetParameters_Request_ q;
    q.parameters_({steps, sampler});
    srv::SetParameters_Response_ r;
    if (set.call(q, r)) {
      out << "[";
      for (size_t i = 0; i < r.results_().size(); i++)
        out << (i ? "," : "") << "{\"successful\":" << (r.results_()[i].successful_() ? "true" : "false")
            << ",\"reason\":" << str(r.results_()[i].reason_()) << "}";
      out << "]";
    } else
      out << "null";
  }
  out << ",\"describe\":";
  {
    srv::DescribeParameters_Request_ q;
    q.names_({"samples"});
    srv::DescribeParameters_Response_ r;
    if (describe.call(q, r)) {
      out << "[";
      for (size_t i = 0; i < r.descriptors_().size(); i++) {
        const auto& d = r.descriptors_()[i];
        out << (i ? "," : "") << "{\"name\":" << str(d.name_()) << ",\"type\":" << unsigned(d.type_())
            << ",\"read_only\":" << (d.read_only_() ? "true" : "false") << ",\"description\":" << str(d.description_());
        if (!d.integer_range_().empty())
          out << ",\"integer_range\":[" << d.integer_range_()[0].from_value_() << "," << d.integer_range_()[0].to_value_()
              << "," << d.integer_range_()[0].step_() << "]";
        out << "}";
      }
      out << "]";
    } else
      out << "null";
  }
  out << ",\"get_after\":" << get_values({"steps", "sampler"});
  out << ",\"types\":";
  {
    srv::GetParameterTypes_Request_ q;
    q.names_({"steps", "output_fps", "sampler", "guidance", "no_such_parameter"});
    srv::GetParameterTypes_Response_ r;
    if (types.call(q, r)) {
      out << "[";
      for (size_t i = 0; i < r.types_().size(); i++) out << (i ? "," : "") << unsigned(r.types_()[i]);
      out << "]";
    } else
      out << "null";
  }
  // All or nothing: a valid `samples` with an out-of-range `steps` changes neither.
  auto atomically = [&](long long samples, long long steps) {
    msg::Parameter_ a, b;
    a.name_("samples");
    a.value_().type_(2);
    a.value_().integer_value_(samples);
    b.name_("steps");
    b.value_().type_(2);
    b.value_().integer_value_(steps);
    srv::SetParametersAtomically_Request_ q;
    q.parameters_({a, b});
    srv::SetParametersAtomically_Response_ r;
    if (!atomic.call(q, r)) return std::string("null");
    return "{\"successful\":" + std::string(r.result_().successful_() ? "true" : "false") +
           ",\"reason\":" + str(r.result_().reason_()) + "}";
  };
  out << ",\"atomic_refused\":" << atomically(2, 5000);
  out << ",\"after_refused\":" << get_values({"samples", "steps"});
  out << ",\"atomic\":" << atomically(2, 5);
  out << ",\"after_atomic\":" << get_values({"samples", "steps"});
  out << ",\"atomic_back\":" << atomically(1, set_steps);
  out << ",\"foreign_replies\":"
      << (list.foreign + get.foreign + set.foreign + describe.foreign + types.foreign + atomic.foreign) << "}";
  std::printf("%s\n", out.str().c_str());
  dp->delete_contained_entities();
  DomainParticipantFactory::get_instance()->delete_participant(dp);
  return 0;
}
